use anytop::eval::rng::*;
fn main() {
    let mut np = NumpyLegacy::seed(10);
    let a: Vec<u64> = (0..20).map(|_| np.randint(185)).collect();
    println!("numpy {:?}", a);
    let mut py = PyRandom::seed(10);
    println!("py {:?} {:?}", py.sample(20, 5), py.sample(20, 5));
}
