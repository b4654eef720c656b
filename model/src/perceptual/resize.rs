//! TF1's `resize_bilinear` (`align_corners = False`, `half_pixel_centers = False`), the resize of
//! FVD's reference preprocessing, as a matrix: output pixel `i` samples input `i · in / out`,
//! clamped at the last pixel. It is separable, so an image resizes as `R_h · X · R_wᵀ`.

use burn::prelude::*;

/// The `[out, input]` interpolation matrix.
pub fn tf_bilinear_weights(input: usize, out: usize) -> Vec<f32> {
    let mut m = vec![0.0f32; out * input];
    let scale = input as f64 / out as f64;
    for i in 0..out {
        let src = i as f64 * scale;
        let i0 = (src.floor() as usize).min(input - 1);
        let i1 = (i0 + 1).min(input - 1);
        let f = (src - i0 as f64) as f32;
        m[i * input + i0] += 1.0 - f;
        m[i * input + i1] += f;
    }
    m
}

pub fn tf_bilinear_matrix<B: Backend>(input: usize, out: usize, device: &B::Device) -> Tensor<B, 2> {
    Tensor::from_data(TensorData::new(tf_bilinear_weights(input, out), [out, input]), device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_size_is_the_identity_and_rows_sum_to_one() {
        let m = tf_bilinear_weights(5, 5);
        for i in 0..5 {
            for j in 0..5 {
                assert_eq!(m[i * 5 + j], if i == j { 1.0 } else { 0.0 });
            }
        }
        let m = tf_bilinear_weights(64, 224);
        for row in m.chunks(64) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn upsampling_samples_without_the_half_pixel_shift() {
        // 2 → 4: sources 0, 0.5, 1, 1.5 (the last clamped to pixel 1).
        let m = tf_bilinear_weights(2, 4);
        assert_eq!(m, vec![1.0, 0.0, 0.5, 0.5, 0.0, 1.0, 0.0, 1.0]);
    }
}
