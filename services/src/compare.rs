//! `mmsim compare`: two evaluations of the same clips, clip by clip.
//!
//! Two runs over one split score the same clips, so their difference is best judged per clip:
//! the mean of the per-clip differences and its interval, and how many clips each run did
//! better, rather than two intervals that overlap.

use std::path::Path;

use anyhow::{Context, Result, bail};
use model::metrics::{ClipScores, Estimate};
use serde::Serialize;

use crate::service::scorer::ScoresFile;

/// One metric of two runs over the clips both scored.
#[derive(Debug, Clone, Serialize)]
pub struct MetricComparison {
    pub metric: &'static str,
    pub a: Estimate,
    pub b: Estimate,
    /// Per clip, `a − b`.
    pub difference: Estimate,
    /// Clips where `a` did better (lower MSE, higher PSNR and SSIM), and where `b` did.
    pub a_better: usize,
    pub b_better: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// Clips both runs scored.
    pub paired: usize,
    /// Clips only one run scored (left out).
    pub only_a: usize,
    pub only_b: usize,
    pub metrics: Vec<MetricComparison>,
}

/// Compares the clips `a` and `b` both scored.
pub fn compare(a: &ScoresFile, b: &ScoresFile) -> Comparison {
    fn by_id(f: &ScoresFile) -> std::collections::BTreeMap<u64, &ClipScores> {
        f.clips.iter().map(|c| (c.scores.clip_id, &c.scores)).collect()
    }
    let (a, b) = (by_id(a), by_id(b));
    let pairs: Vec<(&ClipScores, &ClipScores)> =
        a.iter().filter_map(|(id, x)| b.get(id).map(|y| (*x, *y))).collect();
    let metric = |metric: &'static str, get: fn(&ClipScores) -> f64, lower_is_better: bool| {
        let (xa, xb): (Vec<f64>, Vec<f64>) = pairs.iter().map(|(x, y)| (get(x), get(y))).unzip();
        let diff: Vec<f64> = xa.iter().zip(&xb).map(|(x, y)| x - y).collect();
        let better = |d: f64| if lower_is_better { d < 0.0 } else { d > 0.0 };
        MetricComparison {
            metric,
            a: Estimate::of(&xa),
            b: Estimate::of(&xb),
            difference: Estimate::of(&diff),
            a_better: diff.iter().filter(|&&d| better(d)).count(),
            b_better: diff.iter().filter(|&&d| d != 0.0 && !better(d)).count(),
        }
    };
    Comparison {
        paired: pairs.len(),
        only_a: a.len() - pairs.len(),
        only_b: b.len() - pairs.len(),
        metrics: vec![
            metric("MSE", |c| c.mse, true),
            metric("PSNR", |c| c.psnr, false),
            metric("SSIM", |c| c.ssim, false),
        ],
    }
}

/// Reads `scores.json` from a report or run directory, or the file itself.
pub fn read(path: &Path) -> Result<ScoresFile> {
    let file = if path.is_dir() { path.join("scores.json") } else { path.to_path_buf() };
    let text = std::fs::read_to_string(&file).with_context(|| format!("cannot read `{}`", file.display()))?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "`{}` is not a scores file; expected the `scores.json` of `mmsim eval` or `mmsim up --report`",
            file.display()
        )
    })
}

/// The comparison as a Markdown table.
pub fn markdown(c: &Comparison, a: &str, b: &str) -> String {
    let mut out = format!("A = `{a}`, B = `{b}`: {} clips scored by both", c.paired);
    if c.only_a + c.only_b > 0 {
        out.push_str(&format!(" ({} only by A, {} only by B, left out)", c.only_a, c.only_b));
    }
    out.push_str(
        "\n\n| metric | A | B | A − B per clip | A better | B better |\n|---|---|---|---|---|---|\n",
    );
    for m in &c.metrics {
        out.push_str(&format!(
            "| {} | {} | {} | {:+.5} ± {:.5} | {} | {} |\n",
            m.metric, m.a, m.b, m.difference.mean, m.difference.ci95, m.a_better, m.b_better
        ));
    }
    out
}

pub fn run(a: &Path, b: &Path, json: bool) -> Result<std::process::ExitCode> {
    let c = compare(&read(a)?, &read(b)?);
    if c.paired == 0 {
        bail!(
            "`{}` and `{}` share no clip; expected two evaluations of the same split",
            a.display(),
            b.display()
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&c)?);
    } else {
        print!("{}", markdown(&c, &a.display().to_string(), &b.display().to_string()));
    }
    Ok(std::process::ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::scorer::{ClipReport, Latency};

    fn scores(clips: &[(u64, f64)]) -> ScoresFile {
        let clips: Vec<ClipReport> = clips
            .iter()
            .map(|&(clip_id, mse)| ClipReport {
                scores: ClipScores {
                    clip_id,
                    mse,
                    psnr: model::metrics::psnr(mse),
                    ssim: 1.0 - mse,
                    frame_mse: vec![mse],
                    frame_psnr: vec![model::metrics::psnr(mse)],
                    frame_ssim: vec![1.0 - mse],
                    frame_lpips: None,
                    modalities: String::new(),
                },
                latency: Latency::default(),
            })
            .collect();
        let summary = model::metrics::summarize(&clips.iter().map(|c| c.scores.clone()).collect::<Vec<_>>());
        ScoresFile { clips, summary }
    }

    /// Only shared clips are paired; the difference and the wins are per clip.
    #[test]
    fn two_runs_are_compared_on_the_clips_both_scored() {
        let a = scores(&[(1, 0.10), (2, 0.20), (3, 0.30)]);
        let b = scores(&[(2, 0.25), (3, 0.20), (4, 0.50), (5, 0.5)]);
        let c = compare(&a, &b);
        assert_eq!((c.paired, c.only_a, c.only_b), (2, 1, 2));
        let mse = &c.metrics[0];
        assert!((mse.a.mean - 0.25).abs() < 1e-12 && (mse.b.mean - 0.225).abs() < 1e-12);
        assert!((mse.difference.mean - 0.025).abs() < 1e-12, "{:?}", mse.difference);
        assert_eq!((mse.a_better, mse.b_better), (1, 1));
        // Higher is better for PSNR: clip 2 (A's lower MSE) is A's win there too.
        let psnr = &c.metrics[1];
        assert_eq!((psnr.a_better, psnr.b_better), (1, 1));
        assert!(psnr.difference.mean < 0.0, "A's worse clip loses more PSNR than its better one gains");
        let md = markdown(&c, "a", "b");
        assert!(md.contains("2 clips scored by both (1 only by A, 2 only by B, left out)"), "{md}");
        assert!(md.contains("| MSE | 0.2500 ± "), "{md}");
    }
}
