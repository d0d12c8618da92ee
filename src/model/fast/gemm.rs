//! Matrix products of the fast path on the `gemm` crate (AVX-512 kernels by runtime dispatch). Matrices
//! are strided views of slices, so transposes and column blocks cost nothing. The fast path calls these
//! single-threaded from inside its own parallel loops (rows split across threads); `threads > 1` lets
//! the crate split one large product itself.

/// A read-only strided view: element (r, c) is `data[r * rs + c * cs]`.
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub data: &'a [f32],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl<'a> View<'a> {
    /// A row-major matrix (row stride `rs`), starting at the slice's start.
    pub fn rows(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        View { data, rows, cols, rs, cs: 1 }
    }
    /// The transpose of a row-major `cols x rows` matrix with row stride `rs` (i.e. `M^T` of `M`).
    pub fn transposed(data: &'a [f32], rows: usize, cols: usize, rs: usize) -> Self {
        View { data, rows, cols, rs: 1, cs: rs }
    }
    fn check(&self) {
        if self.rows > 0 && self.cols > 0 {
            let last = (self.rows - 1) * self.rs + (self.cols - 1) * self.cs;
            assert!(last < self.data.len(), "gemm view out of bounds: {}x{} rs {} cs {} over {}", self.rows, self.cols, self.rs, self.cs, self.data.len());
        }
    }
}

/// `dst (m x n, row stride dst_rs) = [dst +] a (m x k) · b (k x n)`; `accumulate` keeps what is in `dst`.
pub fn matmul(dst: &mut [f32], dst_rs: usize, accumulate: bool, a: View, b: View, threads: usize) {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert_eq!(k, b.rows, "gemm inner dimensions");
    a.check();
    b.check();
    if m == 0 || n == 0 {
        return;
    }
    assert!((m - 1) * dst_rs + n <= dst.len(), "gemm destination out of bounds");
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                dst[r * dst_rs..r * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    let par = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: every index touched is inside the slices (checked above); dst does not alias a or b
    // (it is borrowed mutably while they are borrowed shared).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            par,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn strided_products_match_naive() {
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let bt: Vec<f32> = (0..n * k).map(|i| (i as f32 * 0.11).cos()).collect(); // n x k
        let mut c = vec![1f32; m * n];
        matmul(&mut c, n, true, View::rows(&a, m, k, k), View::transposed(&bt, k, n, k), 1);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = 1.0 + (0..k).map(|q| a[i * k + q] * bt[j * k + q]).sum::<f32>();
                assert!((c[i * n + j] - want).abs() < 1e-5);
            }
        }
    }
}
