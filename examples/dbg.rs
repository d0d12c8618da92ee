fn main() {
    for f in std::env::args().skip(1) {
        let b = anytop::bvh::read_bvh(&f).unwrap();
        let a = anytop::motion::Animation::from_local_pose(&b.to_local_pose());
        let face = anytop::skeleton::detect_face_joints(&a.names, &a.parents);
        let foot = anytop::skeleton::foot_joints(&a.names, &a.parents);
        println!("{f} J={} face={:?} foot={}", a.num_joints(), face.map(|fj| fj.map(|j| a.names[j].clone())), foot.len());
        if face.is_none() { println!("   names {:?}", a.names); }
    }
}
