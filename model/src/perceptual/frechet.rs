//! The Fréchet distance between two sets of features, in f64, as `tensorflow_gan` computes it
//! for FVD (`frechet_classifier_distance_from_activations`): unbiased covariances and the trace
//! of the matrix square root from a symmetric eigendecomposition.

/// Mean and unbiased covariance of `n` rows of `d` features.
fn moments(x: &[f64], n: usize, d: usize) -> (Vec<f64>, Vec<f64>) {
    let mut mean = vec![0.0; d];
    for row in x.chunks_exact(d) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += v;
        }
    }
    mean.iter_mut().for_each(|m| *m /= n as f64);
    let mut cov = vec![0.0; d * d];
    for row in x.chunks_exact(d) {
        let c: Vec<f64> = row.iter().zip(&mean).map(|(v, m)| v - m).collect();
        for i in 0..d {
            let ci = c[i];
            for j in i..d {
                cov[i * d + j] += ci * c[j];
            }
        }
    }
    for i in 0..d {
        for j in i..d {
            let v = cov[i * d + j] / (n - 1) as f64;
            cov[i * d + j] = v;
            cov[j * d + i] = v;
        }
    }
    (mean, cov)
}

/// Eigenvalues and eigenvectors (columns of a row-major `n x n`) of a symmetric matrix, by
/// cyclic Jacobi rotations: slow (`O(n^3)` a sweep) but accurate to rounding, which is what a
/// metric on rank-deficient covariances needs.
pub fn symmetric_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = a.to_vec();
    let mut v = vec![0.0; n * n];
    (0..n).for_each(|i| v[i * n + i] = 1.0);
    let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt().max(f64::MIN_POSITIVE);
    for _sweep in 0..100 {
        let off: f64 = (0..n)
            .flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j)))
            .map(|(i, j)| a[i * n + j].powi(2))
            .sum();
        if off.sqrt() <= 1e-15 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                if apq.abs() <= 1e-300 {
                    continue;
                }
                let (app, aqq) = (a[p * n + p], a[q * n + q]);
                let theta = (aqq - app) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
    }
    ((0..n).map(|i| a[i * n + i]).collect(), v)
}

/// tfgan's square root of an eigenvalue: `sqrt` for singular values above `1e-10`, signed by
/// the eigenvalue (an SVD of a symmetric matrix pairs `u = -v` for a negative one).
fn root(l: f64) -> f64 {
    if l.abs() < 1e-10 { l } else { l.signum() * l.abs().sqrt() }
}

fn matmul(a: &[f64], b: &[f64], n: usize) -> Vec<f64> {
    let mut c = vec![0.0; n * n];
    for i in 0..n {
        for k in 0..n {
            let aik = a[i * n + k];
            if aik == 0.0 {
                continue;
            }
            for j in 0..n {
                c[i * n + j] += aik * b[k * n + j];
            }
        }
    }
    c
}

/// `d² = |μ₁ − μ₂|² + tr(Σ₁ + Σ₂ − 2 (Σ₁^½ Σ₂ Σ₁^½)^½)` between `a` (`n_a x d`) and `b` (`n_b x d`).
///
/// # Panics
/// If either set has fewer than two rows (no covariance).
pub fn frechet_distance(a: &[f64], b: &[f64], d: usize) -> f64 {
    let (na, nb) = (a.len() / d, b.len() / d);
    assert!(
        na >= 2 && nb >= 2,
        "the Fréchet distance needs at least two feature rows per set, got {na} and {nb}"
    );
    let (ma, sa) = moments(a, na, d);
    let (mb, sb) = moments(b, nb, d);
    // A = Σ₁^½ = Q g(Λ) Qᵀ.
    let (la, q) = symmetric_eigen(&sa, d);
    let mut sqrt_a = vec![0.0; d * d];
    for k in 0..d {
        let g = root(la[k]);
        for i in 0..d {
            let qik = q[i * d + k] * g;
            for j in 0..d {
                sqrt_a[i * d + j] += qik * q[j * d + k];
            }
        }
    }
    let m = matmul(&matmul(&sqrt_a, &sb, d), &sqrt_a, d);
    // Symmetrise against rounding before the second decomposition.
    let m: Vec<f64> = (0..d * d).map(|k| 0.5 * (m[k] + m[(k % d) * d + k / d])).collect();
    let (lm, _) = symmetric_eigen(&m, d);
    let trace_sqrt: f64 = lm.iter().map(|&l| root(l)).sum();
    let trace = |s: &[f64]| (0..d).map(|i| s[i * d + i]).sum::<f64>();
    let mean_term: f64 = ma.iter().zip(&mb).map(|(x, y)| (x - y).powi(2)).sum();
    trace(&sa) + trace(&sb) - 2.0 * trace_sqrt + mean_term
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_decomposition_reconstructs_the_matrix() {
        let n = 5;
        let a: Vec<f64> = (0..n * n)
            .map(|k| ((k / n + 1) * (k % n + 1)) as f64 + if k / n == k % n { 3.0 } else { 0.0 })
            .collect();
        let a: Vec<f64> = (0..n * n).map(|k| 0.5 * (a[k] + a[(k % n) * n + k / n])).collect();
        let (l, v) = symmetric_eigen(&a, n);
        for i in 0..n {
            for j in 0..n {
                let r: f64 = (0..n).map(|k| v[i * n + k] * l[k] * v[j * n + k]).sum();
                assert!((r - a[i * n + j]).abs() < 1e-10, "({i}, {j}): {r} vs {}", a[i * n + j]);
            }
        }
    }

    #[test]
    fn a_set_is_at_distance_zero_from_itself_and_shifts_add_their_square() {
        let d = 6;
        let x: Vec<f64> = (0..40 * d).map(|k| ((k * 7919) % 97) as f64 / 97.0 - 0.5).collect();
        assert!(frechet_distance(&x, &x, d).abs() < 1e-9);
        let shifted: Vec<f64> =
            x.iter().enumerate().map(|(k, v)| v + if k % d == 2 { 3.0 } else { 0.0 }).collect();
        assert!((frechet_distance(&x, &shifted, d) - 9.0).abs() < 1e-9);
    }
}
