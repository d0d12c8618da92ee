//! `import`: skinned glTF / GLB files → our skeleton + motion types, written as BVH (one file per animation
//! clip, `<rig>__<clip>.bvh`, the layout `preprocess` groups by rig).
//!
//! The skeleton is the skin's joints. Helper joints that deform nothing (IK targets, pole targets: no vertex
//! weight on them or on any joint below them) are dropped unless `keep_helpers`; a deforming joint whose
//! glTF parent was such a helper (e.g. a hoof driven by an IK control) is re-attached to the nearest
//! deforming joint of the bind pose. The BVH uses the conventions of the converted corpora: Y up, world-
//! aligned rest offsets from the bind pose (zero rotations = the bind pose), rotations as world-space
//! deltas from the bind pose re-expressed per parent, positions in the file's units times `scale`.

use crate::bvh::Bvh;
use crate::error::{Error, Result};
use crate::math::{Quat, Vec3};
use std::path::{Path, PathBuf};

pub mod export;

/// The longest clip `import` samples (frames).
pub const MAX_CLIP_FRAMES: usize = 100_000;

/// Options of `anytop import`.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Sampling rate of the clips (default: each clip's own keyframe rate).
    pub fps: Option<f64>,
    /// Multiply positions by this (glTF is in metres; 100 gives centimetres).
    pub scale: f64,
    /// Keep skin joints that deform nothing (IK / pole targets).
    pub keep_helpers: bool,
    /// Rig name (default: the file stem).
    pub name: Option<String>,
}

impl ImportOptions {
    /// The numeric options (`--fps`, `--scale`); errors name the option.
    pub fn validate(&self) -> Result<()> {
        if let Some(fps) = self.fps {
            crate::error::check_real("--fps", fps, 0.0, true, 10_000.0)?;
        }
        if !(self.scale.is_finite() && self.scale > 0.0 && self.scale <= 1e9) {
            return Err(Error::invalid(format!("--scale must be a positive finite number (at most 1e9), not {}", self.scale)));
        }
        Ok(())
    }
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions { fps: None, scale: 100.0, keep_helpers: false, name: None }
    }
}

/// A 4x4 affine transform, row-major `m[row][col]`.
type Mat = [[f64; 4]; 4];

fn mat_mul(a: &Mat, b: &Mat) -> Mat {
    let mut m = [[0.0; 4]; 4];
    for i in 0..4 {
        for j in 0..4 {
            m[i][j] = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

fn trs(t: [f64; 3], r: Quat, s: [f64; 3]) -> Mat {
    let rm = r.normalized().to_matrix();
    let mut m = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = rm[i][j] * s[j];
        }
        m[i][3] = t[i];
    }
    m[3][3] = 1.0;
    m
}

fn position(m: &Mat) -> Vec3 {
    [m[0][3], m[1][3], m[2][3]]
}

/// The rotation of an affine transform with (possibly non-unit) scale.
fn rotation(m: &Mat) -> Quat {
    let mut r = [[0.0; 3]; 3];
    for j in 0..3 {
        let n = (0..3).map(|i| m[i][j] * m[i][j]).sum::<f64>().sqrt().max(1e-12);
        for i in 0..3 {
            r[i][j] = m[i][j] / n;
        }
    }
    Quat::from_matrix(r).normalized()
}

fn gltf_quat(r: [f32; 4]) -> Quat {
    Quat::new(r[3] as f64, r[0] as f64, r[1] as f64, r[2] as f64)
}

/// One animated TRS property of one node.
struct Track {
    node: usize,
    times: Vec<f32>,
    values: Vec<[f32; 4]>,
    kind: u8, // 0 translation, 1 rotation, 2 scale
    step: bool,
}

impl Track {
    fn sample(&self, t: f32) -> [f32; 4] {
        let n = self.times.len();
        if n == 0 {
            return [0.0; 4];
        }
        if t <= self.times[0] {
            return self.values[0];
        }
        if t >= self.times[n - 1] {
            return self.values[n - 1];
        }
        let k = self.times.partition_point(|&x| x <= t).max(1) - 1;
        let (a, b) = (self.values[k], self.values[k + 1]);
        if self.step {
            return a;
        }
        let u = ((t - self.times[k]) / (self.times[k + 1] - self.times[k]).max(1e-12)) as f64;
        if self.kind == 1 {
            let q = crate::skeleton::slerp(gltf_quat(a), gltf_quat(b), u);
            [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
        } else {
            let mut o = [0.0; 4];
            for i in 0..4 {
                o[i] = (a[i] as f64 * (1.0 - u) + b[i] as f64 * u) as f32;
            }
            o
        }
    }
}

/// A rig and its clips read from a glTF file.
pub struct Imported {
    pub name: String,
    /// One BVH per animation clip (with the clip's name); a file without animations gives its bind pose.
    pub clips: Vec<(String, Bvh)>,
    pub dropped_helpers: Vec<String>,
    pub warnings: Vec<String>,
    /// Where the BVH joints come from in the glTF file (for writing clips back onto it).
    pub rig: ImportedRig,
}

/// The glTF side of the imported skeleton: for each BVH joint (End Sites excluded, in BVH order) its node
/// and its bind-pose world matrix (row-major 4x4, the file's units), and the position scale used.
#[derive(Clone, Debug)]
pub struct ImportedRig {
    pub names: Vec<String>,
    pub nodes: Vec<usize>,
    pub bind: Vec<[[f64; 4]; 4]>,
    pub scale: f64,
}

fn load_document(path: &Path) -> Result<(gltf::Document, Vec<Vec<u8>>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    // the gltf crate's validation indexes some arrays before checking the index, and skips animation
    // targets (whose accessors then panic): check those first, then validate
    let g = gltf::Gltf::from_slice_without_validation(&bytes).map_err(|e| Error::codec(path, "not a valid glTF/GLB file", e))?;
    let root = g.document.into_json();
    precheck(&root).map_err(|msg| Error::file(path, format!("not a valid glTF/GLB file: {msg}")))?;
    let document = gltf::Document::from_json(root).map_err(|e| Error::codec(path, "not a valid glTF/GLB file", e))?;
    let g = gltf::Gltf { document, blob: g.blob };
    let mut buffers = Vec::new();
    for b in g.document.buffers() {
        let data = match b.source() {
            gltf::buffer::Source::Bin => g.blob.clone().ok_or_else(|| Error::file(path, "the GLB has no binary chunk"))?,
            gltf::buffer::Source::Uri(uri) if uri.starts_with("data:") => {
                return Err(Error::file(path, "embedded base64 buffers are not supported: export as .glb or with a separate .bin"))
            }
            gltf::buffer::Source::Uri(uri) => {
                let p = uri_path(path, uri);
                std::fs::read(&p).map_err(|e| Error::io(&p, e))?
            }
        };
        if data.len() < b.length() {
            return Err(Error::file(path, format!("buffer {} is truncated ({} of {} bytes)", b.index(), data.len(), b.length())));
        }
        buffers.push(data);
    }
    Ok((g.document, buffers))
}

/// What the gltf crate's readers take for granted and its validation does not check (they panic or
/// overflow otherwise): the indices it uses before validating them (mesh attribute accessors, animation
/// channel targets), a node tree without cycles, accessors that fit their buffer views, and the accessor
/// types the spec prescribes for the data `import` reads (joints, weights, inverse bind matrices, animation
/// keys).
fn precheck(root: &gltf::json::Root) -> std::result::Result<(), String> {
    use gltf::json::accessor::{ComponentType as C, Type as T};
    use gltf::json::validation::Checked::Valid;
    let accessors = root.accessors.len();
    for (i, a) in root.accessors.iter().enumerate() {
        let count = a.count.0;
        if count == 0 {
            return Err(format!("accessors[{i}] has count 0 (at least 1)"));
        }
        if let (Valid(ct), Valid(ty)) = (&a.component_type, &a.type_) {
            let elem = (ct.0.size() * ty.multiplicity()) as u64;
            if let Some(view) = a.buffer_view.and_then(|v| root.buffer_views.get(v.value())) {
                let stride = view.byte_stride.map(|s| s.0 as u64).unwrap_or(elem).max(elem);
                let end = stride.checked_mul(count - 1).and_then(|x| x.checked_add(elem)).and_then(|x| x.checked_add(a.byte_offset.map(|o| o.0).unwrap_or(0)));
                if end.is_none_or(|e| e > view.byte_length.0) {
                    return Err(format!("accessors[{i}] ({count} x {elem} bytes) does not fit its buffer view of {} bytes", view.byte_length.0));
                }
            }
        }
        if let Some(sp) = &a.sparse {
            if sp.count.0 == 0 || sp.count.0 > count {
                return Err(format!("accessors[{i}].sparse.count is {} (1 to the accessor's {count})", sp.count.0));
            }
        }
    }
    // the accessor `k` holds one of `types` with one of `components`
    let kind = |k: usize, what: &str, types: &[T], components: &[C]| -> std::result::Result<(), String> {
        let Some(a) = root.accessors.get(k) else { return Ok(()) }; // the validation reports it
        let ok = matches!(&a.type_, Valid(t) if types.contains(t)) && matches!(&a.component_type, Valid(c) if components.contains(&c.0));
        if ok {
            Ok(())
        } else {
            Err(format!("accessors[{k}] ({what}) is not {types:?} of {components:?}"))
        }
    };
    for m in &root.meshes {
        for p in &m.primitives {
            for (sem, a) in &p.attributes {
                match sem {
                    Valid(gltf::Semantic::Joints(_)) => kind(a.value(), "joint indices", &[T::Vec4], &[C::U8, C::U16])?,
                    Valid(gltf::Semantic::Weights(_)) => kind(a.value(), "joint weights", &[T::Vec4], &[C::F32, C::U8, C::U16])?,
                    _ => {}
                }
            }
        }
    }
    for s in &root.skins {
        if let Some(a) = s.inverse_bind_matrices {
            kind(a.value(), "inverse bind matrices", &[T::Mat4], &[C::F32])?;
        }
    }
    for a in &root.animations {
        for c in &a.channels {
            let Some(sm) = a.samplers.get(c.sampler.value()) else { continue };
            kind(sm.input.value(), "animation key times", &[T::Scalar], &[C::F32])?;
            let keys = [C::F32, C::I8, C::U8, C::I16, C::U16];
            match &c.target.path {
                Valid(gltf::json::animation::Property::Rotation) => kind(sm.output.value(), "rotation keys", &[T::Vec4], &keys)?,
                Valid(gltf::json::animation::Property::MorphTargetWeights) => kind(sm.output.value(), "morph weight keys", &[T::Scalar], &keys)?,
                _ => kind(sm.output.value(), "translation / scale keys", &[T::Vec3], &[C::F32])?,
            }
        }
    }
    for (mi, m) in root.meshes.iter().enumerate() {
        for (pi, p) in m.primitives.iter().enumerate() {
            let targets = p.targets.iter().flatten().flat_map(|t| [t.positions, t.normals, t.tangents]).flatten();
            if let Some(a) = p.attributes.values().copied().chain(p.indices).chain(targets).find(|a| a.value() >= accessors) {
                return Err(format!("meshes[{mi}].primitives[{pi}] uses accessor {}, but the file has {accessors}", a.value()));
            }
        }
    }
    // the node hierarchy is a forest: one parent per node, no cycles (the spec's rule; not validated)
    let nn = root.nodes.len();
    let mut parent = vec![usize::MAX; nn];
    for (i, n) in root.nodes.iter().enumerate() {
        for c in n.children.iter().flatten().map(|c| c.value()).filter(|&c| c < nn) {
            if parent[c] != usize::MAX || c == i {
                return Err(format!("node {c} is a child of several nodes (or of itself): the node hierarchy must be a tree"));
            }
            parent[c] = i;
        }
    }
    for i in 0..nn {
        let (mut p, mut steps) = (parent[i], 0);
        while p != usize::MAX {
            steps += 1;
            if p == i || steps > nn {
                return Err(format!("node {i} is its own ancestor: the node hierarchy has a cycle"));
            }
            p = parent[p];
        }
    }
    for (ai, a) in root.animations.iter().enumerate() {
        for (ci, c) in a.channels.iter().enumerate() {
            if c.target.node.value() >= root.nodes.len() {
                return Err(format!("animations[{ai}].channels[{ci}] targets node {}, but the file has {}", c.target.node.value(), root.nodes.len()));
            }
            if matches!(c.target.path, gltf::json::validation::Checked::Invalid) {
                return Err(format!("animations[{ai}].channels[{ci}] targets an unknown property"));
            }
        }
    }
    Ok(())
}

/// The file a relative glTF URI names (percent-escapes decoded), beside `gltf_file`.
fn uri_path(gltf_file: &Path, uri: &str) -> PathBuf {
    let b = uri.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    gltf_file.parent().unwrap_or(Path::new(".")).join(String::from_utf8_lossy(&out).as_ref())
}

/// Read a skinned glTF/GLB.
pub fn import_gltf(path: &Path, opts: &ImportOptions) -> Result<Imported> {
    opts.validate()?;
    let (doc, buffers) = load_document(path)?;
    let mut warnings = Vec::new();
    let skin = choose_skin(&doc, path, &mut warnings)?;
    let scene = Scene::new(&doc);
    let sj = choose_joints(&skin, &scene, &buffers, opts.keep_helpers, path)?;
    let bind = bind_pose(&skin, &scene, &sj.joints, &buffers);
    let skel = build_skeleton(&scene, &sj, &bind, opts.scale, path, &mut warnings)?;
    let name = rig_name(path, opts);
    let sampled = sample_clips(&doc, &scene, &buffers, opts, path, &mut warnings)?;
    let clips = sampled.into_iter().map(|(clip_name, fps, frames)| (clip_name, clip_bvh(&skel, &frames, fps, opts.scale))).collect();
    let rig = ImportedRig { names: skel.names, nodes: skel.nodes, bind: skel.bind, scale: opts.scale };
    Ok(Imported { name, clips, dropped_helpers: sj.dropped, warnings, rig })
}

/// The glTF node graph and its rest pose (the nodes' default transforms).
struct Scene<'a> {
    nodes: Vec<gltf::Node<'a>>,
    /// Each node's parent node (`usize::MAX` for a root).
    parent: Vec<usize>,
    /// The nodes, parents before children.
    order: Vec<usize>,
    rest_local: Vec<Mat>,
    rest_world: Vec<Mat>,
}

impl<'a> Scene<'a> {
    /// The nodes of `doc` with their parents, their order and their rest transforms.
    fn new(doc: &'a gltf::Document) -> Self {
        let nodes: Vec<gltf::Node> = doc.nodes().collect();
        let mut parent = vec![usize::MAX; nodes.len()];
        for n in &nodes {
            for c in n.children() {
                parent[c.index()] = n.index();
            }
        }
        let rest_local: Vec<Mat> = nodes
            .iter()
            .map(|n| {
                let (t, r, s) = n.transform().decomposed();
                trs(t.map(|v| v as f64), gltf_quat(r), s.map(|v| v as f64))
            })
            .collect();
        let order = node_order(&parent);
        let mut scene = Scene { nodes, parent, order, rest_local, rest_world: Vec::new() };
        scene.rest_world = scene.world_of(&scene.rest_local);
        scene
    }

    /// The world matrices of all nodes given their local ones.
    fn world_of(&self, local: &[Mat]) -> Vec<Mat> {
        let mut w = vec![[[0.0; 4]; 4]; self.nodes.len()];
        for &n in &self.order {
            w[n] = if self.parent[n] == usize::MAX { local[n] } else { mat_mul(&w[self.parent[n]], &local[n]) };
        }
        w
    }
}

/// The skin's joints and which of them the output skeleton keeps.
struct SkinJoints {
    /// The node of each skin joint.
    joints: Vec<usize>,
    /// For each node, its index among the skin joints.
    is_joint: Vec<Option<usize>>,
    /// Whether each skin joint is kept.
    keep: Vec<bool>,
    /// The names of the joints dropped as helpers.
    dropped: Vec<String>,
}

/// The skin whose joints make the skeleton: the first one (with a warning when there are several).
fn choose_skin<'a>(doc: &'a gltf::Document, path: &Path, warnings: &mut Vec<String>) -> Result<gltf::Skin<'a>> {
    let skin = doc.skins().next().ok_or_else(|| Error::file(path, "no skin (skeleton) in this glTF file"))?;
    if doc.skins().count() > 1 {
        warnings.push(format!("{} skins; using the first ('{}')", doc.skins().count(), skin.name().unwrap_or("")));
    }
    Ok(skin)
}

/// The skin's joints, the helpers among them dropped unless `keep_helpers`.
fn choose_joints<'a>(skin: &gltf::Skin<'a>, scene: &Scene<'a>, buffers: &'a [Vec<u8>], keep_helpers: bool, path: &Path) -> Result<SkinJoints> {
    let joints: Vec<usize> = skin.joints().map(|j| j.index()).collect();
    if joints.is_empty() {
        return Err(Error::file(path, "the skin has no joints"));
    }
    let (weighted, any_mesh) = deforming_joints(skin, scene, buffers, joints.len());
    let is_joint: Vec<Option<usize>> = {
        let mut v = vec![None; scene.nodes.len()];
        for (k, &j) in joints.iter().enumerate() {
            v[j] = Some(k);
        }
        v
    };
    let keep = keep_joints(scene, &joints, &is_joint, &weighted, any_mesh, keep_helpers);
    let dropped: Vec<String> = joints.iter().enumerate().filter(|(k, _)| !keep[*k]).map(|(_, &j)| scene.nodes[j].name().unwrap_or("").to_string()).collect();
    Ok(SkinJoints { joints, is_joint, keep, dropped })
}

/// Which skin joints deform (carry vertex weight in a mesh of the skin), and whether the skin has any weighted mesh.
fn deforming_joints<'a>(skin: &gltf::Skin<'a>, scene: &Scene<'a>, buffers: &'a [Vec<u8>], num_joints: usize) -> (Vec<bool>, bool) {
    let get = move |b: gltf::Buffer| buffers.get(b.index()).map(|v| v.as_slice());
    let mut weighted = vec![false; num_joints];
    let mut any_mesh = false;
    for n in &scene.nodes {
        if n.skin().map(|s| s.index()) != Some(skin.index()) {
            continue;
        }
        if let Some(mesh) = n.mesh() {
            for prim in mesh.primitives() {
                let r = prim.reader(get);
                if let (Some(js), Some(ws)) = (r.read_joints(0), r.read_weights(0)) {
                    any_mesh = true;
                    for (j, w) in js.into_u16().zip(ws.into_f32()) {
                        for k in 0..4 {
                            if w[k] > 0.0 && (j[k] as usize) < weighted.len() {
                                weighted[j[k] as usize] = true;
                            }
                        }
                    }
                }
            }
        }
    }
    (weighted, any_mesh)
}

/// Which skin joints to keep: those at or above a deforming joint, less those named like rig controls.
fn keep_joints(scene: &Scene, joints: &[usize], is_joint: &[Option<usize>], weighted: &[bool], any_mesh: bool, keep_helpers: bool) -> Vec<bool> {
    // a joint is kept if it or a skin joint below it deforms, and it is not named like a rig control (IK
    // controls get stray weights in some exports)
    let control = |n: &str| {
        let l = n.to_lowercase();
        l.starts_with("ik") || l.contains("_ik") || l.contains(".ik") || ["pole", "target", "ctrl", "control", "handle"].iter().any(|k| l.contains(k))
    };
    let mut keep = vec![keep_helpers || !any_mesh; joints.len()];
    for (k, &j) in joints.iter().enumerate() {
        if weighted[k] {
            let mut n = j;
            while n != usize::MAX {
                if let Some(kk) = is_joint[n] {
                    keep[kk] = true;
                }
                n = scene.parent[n];
            }
        }
    }
    if !keep_helpers {
        for (k, &j) in joints.iter().enumerate() {
            if control(scene.nodes[j].name().unwrap_or("")) {
                keep[k] = false;
            }
        }
    }
    keep
}

/// The bind-pose world matrix of each skin joint.
fn bind_pose<'a>(skin: &gltf::Skin<'a>, scene: &Scene<'a>, joints: &[usize], buffers: &'a [Vec<u8>]) -> Vec<Mat> {
    let get = move |b: gltf::Buffer| buffers.get(b.index()).map(|v| v.as_slice());
    // bind pose: the skin's inverse bind matrices (in the space of the skinned mesh node), else the nodes'
    // default transforms (they are not always the rest pose: the Quaternius alpaca's are not)
    let mut bind: Vec<Mat> = joints.iter().map(|&j| scene.rest_world[j]).collect();
    if let Some(ibms) = skin.reader(get).read_inverse_bind_matrices() {
        let mesh_world = scene.nodes.iter().find(|n| n.skin().map(|s| s.index()) == Some(skin.index())).map(|n| scene.rest_world[n.index()]);
        let mesh_world = mesh_world.unwrap_or([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]);
        for (k, m) in ibms.enumerate().take(joints.len()) {
            let ibm: Mat = [0, 1, 2, 3].map(|r| [0, 1, 2, 3].map(|c| m[c][r] as f64));
            if let Some(inv) = invert(&ibm) {
                bind[k] = mat_mul(&mesh_world, &inv);
            }
        }
    }
    bind
}

/// The kept skin joints (skin joint indices) and the parent of each (a skin joint index; `None` for a root).
struct KeptTree {
    kept: Vec<usize>,
    parent: Vec<Option<usize>>,
}

impl KeptTree {
    /// The kept joints, each under its nearest kept ancestor.
    fn new(scene: &Scene, sj: &SkinJoints) -> Self {
        let kept: Vec<usize> = (0..sj.joints.len()).filter(|&k| sj.keep[k]).collect();
        let parent: Vec<Option<usize>> = kept
            .iter()
            .map(|&k| {
                let mut n = scene.parent[sj.joints[k]];
                while n != usize::MAX {
                    if let Some(kk) = sj.is_joint[n] {
                        if sj.keep[kk] {
                            return Some(kk);
                        }
                    }
                    n = scene.parent[n];
                }
                None
            })
            .collect();
        KeptTree { kept, parent }
    }

    /// The position in `kept` of skin joint `k`.
    fn index(&self, k: usize) -> usize {
        self.kept.iter().position(|&x| x == k).expect("kept")
    }

    /// Whether kept joint `i` is kept joint `root` or below it.
    fn is_under(&self, i: usize, root: usize) -> bool {
        let mut p = Some(self.kept[i]);
        while let Some(q) = p {
            if q == self.kept[root] {
                return true;
            }
            p = self.parent[self.index(q)];
        }
        false
    }

    /// The number of kept joints at or below kept joint `i`.
    fn subtree_size(&self, i: usize) -> usize {
        (0..self.kept.len()).filter(|&k| self.is_under(k, i)).count()
    }
}

/// The output skeleton, in BVH joint order.
struct Skeleton {
    names: Vec<String>,
    /// The parent of each joint (-1 for the root).
    parents: Vec<i64>,
    /// The bind-pose world matrix of each joint.
    bind: Vec<Mat>,
    /// The glTF node of each joint.
    nodes: Vec<usize>,
    /// The rest offsets, scaled.
    offsets: Vec<Vec3>,
    /// The bind-pose world rotation of each joint.
    bind_rot: Vec<Quat>,
    /// The End Site offset of each joint (used for the end joints).
    end_site: Vec<Vec3>,
}

/// The output skeleton: kept joints, parent = nearest kept ancestor, orphans re-attached by proximity.
fn build_skeleton(scene: &Scene, sj: &SkinJoints, bind: &[Mat], scale: f64, path: &Path, warnings: &mut Vec<String>) -> Result<Skeleton> {
    let mut tree = KeptTree::new(scene, sj);
    let (roots, main) = main_root(&tree, path)?;
    attach_orphans(&mut tree, &roots, main, bind, |k| scene.nodes[sj.joints[k]].name().unwrap_or(""), warnings);
    let out_order = depth_first_order(&tree, main);
    let pos_in_out: Vec<usize> = {
        let mut v = vec![usize::MAX; tree.kept.len()];
        for (o, &i) in out_order.iter().enumerate() {
            v[i] = o;
        }
        v
    };
    let (kept, joints) = (&tree.kept, &sj.joints);
    let names: Vec<String> = out_order.iter().map(|&i| scene.nodes[joints[kept[i]]].name().map(String::from).unwrap_or_else(|| format!("joint{}", joints[kept[i]]))).collect();
    let parents: Vec<i64> = out_order.iter().map(|&i| tree.parent[i].map(|p| pos_in_out[tree.index(p)] as i64).unwrap_or(-1)).collect();
    let bind_out: Vec<Mat> = out_order.iter().map(|&i| bind[kept[i]]).collect();
    let node_out: Vec<usize> = out_order.iter().map(|&i| joints[kept[i]]).collect();
    let offsets = rest_offsets(&bind_out, &parents, scale);
    let bind_rot: Vec<Quat> = bind_out.iter().map(rotation).collect();
    // glTF has no bone lengths: an end joint's End Site points along its bone axis (local +Y, Blender's
    // convention) at half its own offset length, as the converted corpus does
    let end_site: Vec<Vec3> = (0..out_order.len())
        .map(|j| {
            let len = crate::math::norm(offsets[j]) * 0.5;
            bind_rot[j].rotate([0.0, len, 0.0])
        })
        .collect();
    Ok(Skeleton { names, parents, bind: bind_out, nodes: node_out, offsets, bind_rot, end_site })
}

/// The roots of the kept joints, and the main one: the root with the most joints at or below it.
fn main_root(tree: &KeptTree, path: &Path) -> Result<(Vec<usize>, usize)> {
    let roots: Vec<usize> = (0..tree.kept.len()).filter(|&i| tree.parent[i].is_none()).collect();
    let main = *roots.iter().max_by_key(|&&i| tree.subtree_size(i)).ok_or_else(|| Error::file(path, "the skeleton has no root"))?;
    Ok((roots, main))
}

/// Hangs every root but the main one on the nearest (bind pose) leaf of the main tree, with a warning naming both.
fn attach_orphans<'n>(tree: &mut KeptTree, roots: &[usize], main: usize, bind: &[Mat], joint_name: impl Fn(usize) -> &'n str, warnings: &mut Vec<String>) {
    // orphans (deforming joints under a dropped control) hang on the nearest leaf of the main tree
    let main_tree: Vec<usize> = (0..tree.kept.len()).filter(|&i| tree.is_under(i, main)).collect();
    let leaves: Vec<usize> = main_tree.iter().copied().filter(|&i| !tree.parent.iter().any(|p| *p == Some(tree.kept[i]))).collect();
    for &r in roots {
        if r == main {
            continue;
        }
        let pr = position(&bind[tree.kept[r]]);
        let pool = if leaves.is_empty() { &main_tree } else { &leaves };
        let d = |i: usize| crate::math::norm(crate::math::sub(position(&bind[tree.kept[i]]), pr));
        let best = *pool.iter().min_by(|&&a, &&b| d(a).partial_cmp(&d(b)).unwrap_or(std::cmp::Ordering::Equal)).expect("the main root is there");
        tree.parent[r] = Some(tree.kept[best]);
        warnings.push(format!("joint '{}' hangs under a dropped helper; attached to the nearest end joint '{}'", joint_name(tree.kept[r]), joint_name(tree.kept[best])));
    }
}

/// The kept joints (indices into `tree.kept`) in depth-first order from the main root, children in skin order.
fn depth_first_order(tree: &KeptTree, main: usize) -> Vec<usize> {
    let mut children: Vec<Vec<usize>> = vec![vec![]; tree.kept.len()];
    for i in 0..tree.kept.len() {
        if let Some(p) = tree.parent[i] {
            children[tree.index(p)].push(i);
        }
    }
    let mut out_order = Vec::new();
    let mut stack = vec![main];
    while let Some(i) = stack.pop() {
        out_order.push(i);
        for &c in children[i].iter().rev() {
            stack.push(c);
        }
    }
    out_order
}

/// The rest offsets of the joints: bind-pose position relative to the parent's (the root's absolute), times `s`.
fn rest_offsets(bind_out: &[Mat], parents: &[i64], s: f64) -> Vec<Vec3> {
    (0..bind_out.len())
        .map(|j| {
            let p = position(&bind_out[j]);
            let q = if parents[j] < 0 { [0.0; 3] } else { position(&bind_out[parents[j] as usize]) };
            [(p[0] - q[0]) * s, (p[1] - q[1]) * s, (p[2] - q[2]) * s]
        })
        .collect()
}

/// The rig name: `--name`, else the file stem.
fn rig_name(path: &Path, opts: &ImportOptions) -> String {
    opts.name.clone().unwrap_or_else(|| path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("rig".into()))
}

/// A clip sampled for every node: its name, its frame rate and the world matrices of each frame.
type SampledClip = (String, f64, Vec<Vec<Mat>>);

/// Every animation sampled (the bind pose as a one-frame clip, with a warning, when there is none).
fn sample_clips<'a>(doc: &'a gltf::Document, scene: &Scene<'a>, buffers: &'a [Vec<u8>], opts: &ImportOptions, path: &Path, warnings: &mut Vec<String>) -> Result<Vec<SampledClip>> {
    let anims: Vec<gltf::Animation> = doc.animations().collect();
    if anims.is_empty() {
        warnings.push("no animations: writing the bind pose as a one-frame clip".into());
        return Ok(vec![("bind_pose".into(), opts.fps.unwrap_or(30.0), vec![scene.rest_world.clone()])]);
    }
    anims.iter().enumerate().map(|(ai, a)| sample_clip(ai, a, scene, buffers, opts, path)).collect::<Result<Vec<_>>>()
}

/// Animation `ai` sampled at `--fps` (else its keyframe rate) from time 0 to its last key.
fn sample_clip<'a>(ai: usize, a: &gltf::Animation<'a>, scene: &Scene<'a>, buffers: &'a [Vec<u8>], opts: &ImportOptions, path: &Path) -> Result<SampledClip> {
    let get = move |b: gltf::Buffer<'a>| buffers.get(b.index()).map(|v| v.as_slice());
    let clip_name = a.name().map(String::from).unwrap_or_else(|| format!("clip{ai}"));
    let tracks = read_tracks(a, &get);
    let dur = tracks.iter().filter_map(|t| t.times.last().copied()).fold(0f32, f32::max) as f64;
    let fps = opts.fps.unwrap_or_else(|| keyframe_rate(&tracks));
    let frames = dur * fps;
    if !(frames.is_finite() && frames <= MAX_CLIP_FRAMES as f64) {
        return Err(Error::file(path, format!("clip '{}' lasts {dur} s at {fps} fps: more than {MAX_CLIP_FRAMES} frames", crate::error::excerpt(&clip_name, 60))));
    }
    let nf = frames.round() as usize + 1;
    let frames = (0..nf).map(|f| sample_frame(scene, &tracks, (f as f64 / fps) as f32)).collect();
    Ok((clip_name, fps, frames))
}

/// The world matrices of all nodes at time `t`: animated nodes from their tracks, the others at rest.
fn sample_frame(scene: &Scene, tracks: &[Track], t: f32) -> Vec<Mat> {
    let nn = scene.nodes.len();
    let mut local = scene.rest_local.clone();
    let mut tr: Vec<([f64; 3], Quat, [f64; 3])> = scene
        .nodes
        .iter()
        .map(|n| {
            let (t, r, s) = n.transform().decomposed();
            (t.map(|v| v as f64), gltf_quat(r), s.map(|v| v as f64))
        })
        .collect();
    let mut touched = vec![false; nn];
    for tk in tracks {
        let v = tk.sample(t);
        touched[tk.node] = true;
        match tk.kind {
            0 => tr[tk.node].0 = [v[0] as f64, v[1] as f64, v[2] as f64],
            1 => tr[tk.node].1 = gltf_quat(v),
            _ => tr[tk.node].2 = [v[0] as f64, v[1] as f64, v[2] as f64],
        }
    }
    for n in 0..nn {
        if touched[n] {
            local[n] = trs(tr[n].0, tr[n].1, tr[n].2);
        }
    }
    scene.world_of(&local)
}

/// A sampled clip as BVH on the output skeleton: rotations as world-space deltas from the bind pose, per parent.
fn clip_bvh(skel: &Skeleton, frames: &[Vec<Mat>], fps: f64, s: f64) -> Bvh {
    let (names, parents, node_out, bind_rot) = (&skel.names, &skel.parents, &skel.nodes, &skel.bind_rot);
    let nj = names.len();
    let nf = frames.len();
    let mut rotations = Vec::with_capacity(nf * nj);
    let mut translations = Vec::with_capacity(nf * nj);
    for w in frames {
        // world-space delta from the bind pose, then local per parent
        let delta: Vec<Quat> = (0..nj).map(|j| (rotation(&w[node_out[j]]) * bind_rot[j].inverse()).normalized()).collect();
        for j in 0..nj {
            let p = position(&w[node_out[j]]);
            if parents[j] < 0 {
                rotations.push(delta[j]);
                translations.push([p[0] * s, p[1] * s, p[2] * s]);
            } else {
                let pj = parents[j] as usize;
                let q = position(&w[node_out[pj]]);
                let inv = delta[pj].inverse();
                rotations.push((inv * delta[j]).normalized());
                let d = inv.rotate([(p[0] - q[0]) * s, (p[1] - q[1]) * s, (p[2] - q[2]) * s]);
                translations.push(d);
            }
        }
    }
    let pose = crate::skeleton::Animation { names: names.clone(), parents: parents.clone(), offsets: skel.offsets.clone(), rotations, positions: translations, num_frames: nf };
    use crate::math::Axis;
    let mut bvh = Bvh::from_animation(&pose, 1.0 / fps, [Axis::Z, Axis::Y, Axis::X], true);
    for e in 0..bvh.joints.len() {
        if let (true, Some(p)) = (bvh.joints[e].end_site, bvh.joints[e].parent) {
            if let Some(j) = names.iter().position(|n| *n == bvh.joints[p].name) {
                bvh.joints[e].offset = skel.end_site[j];
            }
        }
    }
    bvh
}

fn read_tracks<'a>(a: &gltf::Animation<'a>, get: &(impl Fn(gltf::Buffer<'a>) -> Option<&'a [u8]> + Clone)) -> Vec<Track> {
    use gltf::animation::util::ReadOutputs;
    let mut out = Vec::new();
    for ch in a.channels() {
        let r = ch.reader(get.clone());
        let Some(times) = r.read_inputs().map(|i| i.collect::<Vec<f32>>()) else { continue };
        let interp = ch.sampler().interpolation();
        let (kind, mut values): (u8, Vec<[f32; 4]>) = match r.read_outputs() {
            Some(ReadOutputs::Translations(t)) => (0, t.map(|v| [v[0], v[1], v[2], 0.0]).collect()),
            Some(ReadOutputs::Rotations(q)) => (1, q.into_f32().collect()),
            Some(ReadOutputs::Scales(s)) => (2, s.map(|v| [v[0], v[1], v[2], 0.0]).collect()),
            _ => continue,
        };
        if interp == gltf::animation::Interpolation::CubicSpline {
            // (in-tangent, value, out-tangent) per key: keep the values
            values = values.chunks(3).filter(|c| c.len() == 3).map(|c| c[1]).collect();
        }
        if values.len() != times.len() {
            continue;
        }
        out.push(Track { node: ch.target().node().index(), times, values, kind, step: interp == gltf::animation::Interpolation::Step });
    }
    out
}

/// The keyframe rate of a clip: 1 / the median key spacing of its densest track (30 if it has none),
/// snapped to a whole number of frames per second when within 0.1 %.
fn keyframe_rate(tracks: &[Track]) -> f64 {
    let Some(t) = tracks.iter().max_by_key(|t| t.times.len()).filter(|t| t.times.len() >= 2) else { return 30.0 };
    let mut d: Vec<f64> = t.times.windows(2).map(|w| (w[1] - w[0]) as f64).filter(|&x| x > 1e-6).collect();
    if d.is_empty() {
        return 30.0;
    }
    d.sort_by(|a, b| a.partial_cmp(b).unwrap_or(std::cmp::Ordering::Equal));
    let fps = 1.0 / d[d.len() / 2];
    if (fps - fps.round()).abs() < 1e-3 * fps {
        fps.round()
    } else {
        fps
    }
}

fn node_order(parent: &[usize]) -> Vec<usize> {
    let n = parent.len();
    let mut depth = vec![0usize; n];
    for i in 0..n {
        let mut p = parent[i];
        let mut d = 0;
        while p != usize::MAX && d <= n {
            d += 1;
            p = parent[p];
        }
        depth[i] = d;
    }
    let mut o: Vec<usize> = (0..n).collect();
    o.sort_by_key(|&i| depth[i]);
    o
}

fn invert(m: &Mat) -> Option<Mat> {
    // affine inverse: [A t; 0 1]^-1 = [A^-1, -A^-1 t], A^-1 = adj(A) / det(A)
    let a = |i: usize, j: usize| m[i][j];
    let det = a(0, 0) * (a(1, 1) * a(2, 2) - a(1, 2) * a(2, 1)) - a(0, 1) * (a(1, 0) * a(2, 2) - a(1, 2) * a(2, 0)) + a(0, 2) * (a(1, 0) * a(2, 1) - a(1, 1) * a(2, 0));
    if det.abs() < 1e-20 {
        return None;
    }
    let mut out = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            // cofactor of (j, i)
            let (r1, r2) = ((j + 1) % 3, (j + 2) % 3);
            let (c1, c2) = ((i + 1) % 3, (i + 2) % 3);
            out[i][j] = (a(r1, c1) * a(r2, c2) - a(r1, c2) * a(r2, c1)) / det;
        }
    }
    for i in 0..3 {
        out[i][3] = -(0..3).map(|k| out[i][k] * m[k][3]).sum::<f64>();
    }
    out[3][3] = 1.0;
    Some(out)
}

/// `anytop import`: every clip of every file as `<out>/<rig>__<clip>.bvh`; returns the written files. All
/// inputs are read before anything is written, and the files appear in `out` together (or, on an error,
/// none of them).
pub fn import_files(inputs: &[PathBuf], out: &Path, opts: &ImportOptions) -> Result<(Vec<PathBuf>, Vec<String>)> {
    opts.validate()?;
    let mut notes = Vec::new();
    let mut imported = Vec::new();
    for p in inputs {
        let im = import_gltf(p, opts)?;
        if !im.dropped_helpers.is_empty() {
            notes.push(format!("{}: dropped helper joints {}", p.display(), im.dropped_helpers.join(", ")));
        }
        notes.extend(im.warnings.iter().map(|w| format!("{}: {w}", p.display())));
        imported.push(im);
    }
    let staging = crate::io::Staging::new(out)?;
    let mut files = Vec::new();
    let mut names = std::collections::BTreeSet::new();
    for im in &imported {
        for (k, (clip, bvh)) in im.clips.iter().enumerate() {
            let safe: String = clip.chars().map(|c| if c.is_alphanumeric() || c == '_' || c == '-' || c == '.' { c } else { '_' }).collect();
            let mut name = format!("{}__{}.bvh", im.name, safe);
            if !names.insert(name.clone()) {
                // two clips (or two files' clips) with the same cleaned name: keep both
                name = format!("{}__{}_{k}.bvh", im.name, safe);
                names.insert(name.clone());
                notes.push(format!("{} has two clips named '{clip}': the second is written as {name}", im.name));
            }
            let f = staging.path().join(&name);
            crate::bvh::write_bvh(bvh, &f)?;
            files.push(f);
        }
    }
    let files = staging.commit(&files)?;
    Ok((files, notes))
}
