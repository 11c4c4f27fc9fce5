//! Dense matrix products for the projection and the leaf integrals: `matrixmultiply`'s kernels
//! (runtime AVX2/FMA dispatch, so results agree across CPUs to rounding, not bit for bit), blocks of
//! rows over the threads.

use rayon::prelude::*;

/// `A B` for row-major `A` (`rows x k`) and `B` given by its strides (`b[i * row_stride + j *
/// col_stride]` is `B[i][j]`, `k x n`), as a row-major `rows x n` matrix.
pub fn par_matmul(a: &[f64], rows: usize, k: usize, b: &[f64], row_stride: usize, col_stride: usize, n: usize) -> Vec<f64> {
    assert_eq!(a.len(), rows * k, "A has {} values, not {rows} x {k}", a.len());
    if k > 0 && n > 0 {
        let last = (k - 1) * row_stride + (n - 1) * col_stride;
        assert!(last < b.len(), "B ({} values) is smaller than {k} x {n} with strides {row_stride}, {col_stride}", b.len());
    }
    let mut out = vec![0.0; rows * n];
    if n == 0 {
        return out;
    }
    let block = rows.div_ceil(4 * rayon::current_num_threads()).max(1);
    out.par_chunks_mut(block * n).enumerate().for_each(|(i, o)| {
        let r = o.len() / n;
        let a = &a[i * block * k..(i * block + r) * k];
        // SAFETY: a is r x k row-major, B's last element read is in bounds (checked above), o is r x n.
        unsafe {
            matrixmultiply::dgemm(r, k, n, 1.0, a.as_ptr(), k as isize, 1, b.as_ptr(), row_stride as isize, col_stride as isize,
                0.0, o.as_mut_ptr(), n as isize, 1);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_match_the_definition() {
        let (rows, k, n) = (37, 11, 5);
        let a: Vec<f64> = (0..rows * k).map(|i| ((i * 7919) % 97) as f64 / 97.0 - 0.5).collect();
        let b: Vec<f64> = (0..k * n).map(|i| ((i * 104729) % 89) as f64 / 89.0 - 0.5).collect();
        // B row-major (strides n, 1), and the same B stored transposed (strides 1, k).
        let bt: Vec<f64> = (0..n * k).map(|t| b[(t % k) * n + t / k]).collect();
        for (m, rs, cs) in [(&b, n, 1), (&bt, 1, k)] {
            let c = par_matmul(&a, rows, k, m, rs, cs, n);
            for i in 0..rows {
                for j in 0..n {
                    let want: f64 = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
                    assert!((c[i * n + j] - want).abs() < 1e-14, "({i}, {j})");
                }
            }
        }
        assert!(par_matmul(&[], 0, 3, &b, n, 1, n).is_empty());
    }
}
