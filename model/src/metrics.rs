//! Frame metrics of predicted against true frames: MSE, PSNR and SSIM, per frame and per clip,
//! and their aggregation over clips with a confidence interval.
//!
//! Frames are compared in [0, 1]. Only predicted frames are scored: the context frames the
//! model was given are not (MMVidSim's `metric.py` scores them too, which flatters every model).

use serde::{Deserialize, Serialize};

/// `[F, 3, H, W]` u8 frames to [0, 1] floats.
pub fn to_unit(frames: &[u8]) -> Vec<f64> {
    frames.iter().map(|&v| v as f64 / 255.0).collect()
}

/// Mean squared error of two equally long images in [0, 1].
pub fn mse(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "images of different sizes");
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f64>() / a.len() as f64
}

/// Peak signal-to-noise ratio in dB for a peak of 1, capped at 100 dB for identical images.
pub fn psnr(mse: f64) -> f64 {
    if mse < 1e-10 { 100.0 } else { -10.0 * mse.log10() }
}

/// SSIM (Wang et al. 2004) with an 11x11 Gaussian window (σ = 1.5), K1 = 0.01, K2 = 0.03,
/// averaged over channels and valid window positions; images smaller than the window use a
/// window of their size.
///
/// # Shapes
/// - `a`, `b`: `[3, H, W]` in [0, 1]
pub fn ssim(a: &[f64], b: &[f64], h: usize, w: usize) -> f64 {
    let channels = a.len() / (h * w);
    let size = 11.min(h).min(w);
    let sigma = 1.5 * size as f64 / 11.0;
    let half = (size as f64 - 1.0) / 2.0;
    let g: Vec<f64> =
        (0..size).map(|i| (-((i as f64 - half).powi(2)) / (2.0 * sigma * sigma)).exp()).collect();
    let gs: f64 = g.iter().sum();
    let g: Vec<f64> = g.iter().map(|v| v / gs).collect();
    let (c1, c2) = (0.01f64.powi(2), 0.03f64.powi(2));
    let mut total = 0.0;
    let mut count = 0usize;
    for c in 0..channels {
        let plane = |x: &[f64]| x[c * h * w..(c + 1) * h * w].to_vec();
        let (pa, pb) = (plane(a), plane(b));
        for y0 in 0..=h - size {
            for x0 in 0..=w - size {
                let (mut ma, mut mb, mut saa, mut sbb, mut sab) = (0.0, 0.0, 0.0, 0.0, 0.0);
                for dy in 0..size {
                    for dx in 0..size {
                        let wgt = g[dy] * g[dx];
                        let (va, vb) = (pa[(y0 + dy) * w + x0 + dx], pb[(y0 + dy) * w + x0 + dx]);
                        ma += wgt * va;
                        mb += wgt * vb;
                        saa += wgt * va * va;
                        sbb += wgt * vb * vb;
                        sab += wgt * va * vb;
                    }
                }
                let (va, vb, cov) = (saa - ma * ma, sbb - mb * mb, sab - ma * mb);
                total +=
                    ((2.0 * ma * mb + c1) * (2.0 * cov + c2)) / ((ma * ma + mb * mb + c1) * (va + vb + c2));
                count += 1;
            }
        }
    }
    total / count as f64
}

/// The metrics of one clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClipScores {
    pub clip_id: u64,
    pub mse: f64,
    pub psnr: f64,
    pub ssim: f64,
    /// Per predicted frame, in order.
    pub frame_mse: Vec<f64>,
    pub frame_psnr: Vec<f64>,
    pub frame_ssim: Vec<f64>,
    /// LPIPS per predicted frame, when its weights are installed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_lpips: Option<Vec<f64>>,
    /// The modalities that conditioned the prediction.
    pub modalities: String,
}

/// One clip's pixels, u8 `[F, 3, H, W]`: the predicted and the true future, and the context
/// frames before them where they are known.
#[derive(Debug, Clone, Copy)]
pub struct ClipPixels<'a> {
    pub context: Option<&'a [u8]>,
    pub predicted: &'a [u8],
    pub truth: &'a [u8],
    /// Predicted (and true) frames.
    pub frames: usize,
    pub height: usize,
    pub width: usize,
}

impl ClipPixels<'_> {
    /// Values in one frame.
    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }

    /// Context frames (0 where the context is not known).
    pub fn context_frames(&self) -> usize {
        self.context.map_or(0, |c| c.len() / self.frame_len())
    }
}

/// Scores the predicted frames against the true ones (the context is not scored).
pub fn score_clip(clip_id: u64, clip: &ClipPixels) -> ClipScores {
    let (p, t) = (to_unit(clip.predicted), to_unit(clip.truth));
    let (frames, h, w, n) = (clip.frames, clip.height, clip.width, clip.frame_len());
    let mut s = ClipScores {
        clip_id,
        mse: 0.0,
        psnr: 0.0,
        ssim: 0.0,
        frame_mse: Vec::new(),
        frame_psnr: Vec::new(),
        frame_ssim: Vec::new(),
        frame_lpips: None,
        modalities: String::new(),
    };
    for f in 0..frames {
        let (pf, tf) = (&p[f * n..(f + 1) * n], &t[f * n..(f + 1) * n]);
        let m = mse(pf, tf);
        s.frame_mse.push(m);
        s.frame_psnr.push(psnr(m));
        s.frame_ssim.push(ssim(pf, tf, h, w));
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    s.mse = mean(&s.frame_mse);
    s.psnr = mean(&s.frame_psnr);
    s.ssim = mean(&s.frame_ssim);
    s
}

/// A mean over clips with its 95 % confidence interval (normal approximation, `1.96 · s / √n`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Estimate {
    pub mean: f64,
    pub ci95: f64,
    pub n: usize,
}

impl Estimate {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self { mean: f64::NAN, ci95: f64::NAN, n };
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var =
            if n > 1 { values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64 } else { 0.0 };
        Self { mean, ci95: 1.96 * (var / n as f64).sqrt(), n }
    }
}

impl std::fmt::Display for Estimate {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:.4} ± {:.4}", self.mean, self.ci95)
    }
}

/// Aggregated metrics of an evaluation run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub clips: usize,
    pub mse: Estimate,
    pub psnr: Estimate,
    pub ssim: Estimate,
    /// Per predicted frame: the temporal drift.
    pub frame_mse: Vec<Estimate>,
    pub frame_psnr: Vec<Estimate>,
    pub frame_ssim: Vec<Estimate>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lpips: Option<Estimate>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_lpips: Option<Vec<Estimate>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fvd: Option<Fvd>,
    /// Why a metric is missing (weights not installed, too few frames).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// FVD of an evaluation run, with the protocol it was computed under.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Fvd {
    pub fvd: f64,
    pub clips: usize,
    /// Frames per video given to I3D (context and predicted frames together).
    pub frames: usize,
    pub protocol: String,
}

pub fn summarize(clips: &[ClipScores]) -> Summary {
    let col = |f: &dyn Fn(&ClipScores) -> f64| Estimate::of(&clips.iter().map(f).collect::<Vec<_>>());
    let frames = clips.first().map_or(0, |c| c.frame_mse.len());
    let per_frame = |f: &dyn Fn(&ClipScores, usize) -> f64| {
        (0..frames).map(|k| Estimate::of(&clips.iter().map(|c| f(c, k)).collect::<Vec<_>>())).collect()
    };
    let with_lpips: Vec<&ClipScores> = clips.iter().filter(|c| c.frame_lpips.is_some()).collect();
    let (lpips, frame_lpips) = if !with_lpips.is_empty() && with_lpips.len() == clips.len() {
        let lp = |c: &ClipScores| c.frame_lpips.as_ref().expect("filtered").clone();
        let means: Vec<f64> = with_lpips.iter().map(|c| lp(c).iter().sum::<f64>() / frames as f64).collect();
        let per: Vec<Estimate> = (0..frames)
            .map(|k| Estimate::of(&with_lpips.iter().map(|c| lp(c)[k]).collect::<Vec<_>>()))
            .collect();
        (Some(Estimate::of(&means)), Some(per))
    } else {
        (None, None)
    };
    Summary {
        clips: clips.len(),
        mse: col(&|c| c.mse),
        psnr: col(&|c| c.psnr),
        ssim: col(&|c| c.ssim),
        frame_mse: per_frame(&|c, k| c.frame_mse[k]),
        frame_psnr: per_frame(&|c, k| c.frame_psnr[k]),
        frame_ssim: per_frame(&|c, k| c.frame_ssim[k]),
        lpips,
        frame_lpips,
        fvd: None,
        notes: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_frames_score_perfectly() {
        let a: Vec<u8> = (0..2 * 3 * 16 * 16).map(|i| (i * 7 % 256) as u8).collect();
        let pixels = ClipPixels { context: None, predicted: &a, truth: &a, frames: 2, height: 16, width: 16 };
        let s = score_clip(3, &pixels);
        assert_eq!(s.mse, 0.0);
        assert_eq!(s.psnr, 100.0);
        assert!((s.ssim - 1.0).abs() < 1e-12);
    }

    #[test]
    fn psnr_of_a_known_error() {
        // Every pixel off by 0.1: MSE 0.01, PSNR 20 dB.
        let a = vec![0.5; 300];
        let b = vec![0.6; 300];
        assert!((mse(&a, &b) - 0.01).abs() < 1e-12);
        assert!((psnr(mse(&a, &b)) - 20.0).abs() < 1e-9);
    }

    #[test]
    fn ssim_falls_with_structure_lost() {
        let (h, w) = (16, 16);
        let a: Vec<f64> = (0..3 * h * w).map(|i| (i % w) as f64 / w as f64).collect();
        let noisy: Vec<f64> = a
            .iter()
            .enumerate()
            .map(|(i, v)| (v + if i % 2 == 0 { 0.2 } else { -0.2 }).clamp(0.0, 1.0))
            .collect();
        let flat = vec![0.5; 3 * h * w];
        let s_noisy = ssim(&a, &noisy, h, w);
        let s_flat = ssim(&a, &flat, h, w);
        assert!(s_noisy < 0.9 && s_flat < s_noisy.max(0.5), "{s_noisy} {s_flat}");
    }

    #[test]
    fn confidence_intervals_shrink_with_more_clips() {
        let few = Estimate::of(&[1.0, 2.0, 3.0, 4.0]);
        let many = Estimate::of(&(0..400).map(|i| (i % 4 + 1) as f64).collect::<Vec<_>>());
        assert!((few.mean - 2.5).abs() < 1e-12 && (many.mean - 2.5).abs() < 1e-12);
        assert!(many.ci95 < few.ci95 / 5.0);
    }
}
