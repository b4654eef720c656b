//! The run report: a Markdown metric table, PNG strips (context | predicted | truth) per clip,
//! and the per-frame error drift plot (the paper's "temporal drift" figure).

use std::fmt::Write as _;
use std::path::Path;

use model::metrics::{ClipPixels, ClipScores, Estimate, summarize};
use shared_types::pipeline::Pipeline;

use crate::plot::{Canvas, Series, line_plot};
use crate::service::scorer::ScoresFile;

/// Strips are written for this many clips at most.
pub const MAX_STRIPS: usize = 24;
const SCALE: usize = 4;

/// `strips/clip_<id>.png` for a scored clip (the scorer writes at most [`MAX_STRIPS`] a run).
pub fn write_clip_strip(dir: &Path, s: &ClipScores, clip: &ClipPixels) -> std::io::Result<()> {
    let strips = dir.join("strips");
    std::fs::create_dir_all(&strips)?;
    let title = format!("clip {}  mse {:.4}  psnr {:.1}  {}", s.clip_id, s.mse, s.psnr, s.modalities);
    write_strip(&strips.join(format!("clip_{}.png", s.clip_id)), &title, clip)
}

/// A PNG of one clip: a row of context frames, one of predicted, one of true frames.
pub fn write_strip(path: &Path, title: &str, clip: &ClipPixels) -> std::io::Result<()> {
    let (f, h, w, n) = (clip.frames, clip.height, clip.width, clip.frame_len());
    let hx = clip.context_frames();
    let (cell_w, cell_h) = (w * SCALE + 4, h * SCALE + 4);
    let label = 96;
    let cols = f.max(hx);
    let mut c = Canvas::new(label + cols * cell_w, 3 * cell_h + 16);
    c.text(2, 2, title, [0, 0, 0]);
    let rows: [(&str, Option<&[u8]>, usize); 3] = [
        ("context", clip.context, hx),
        ("predicted", Some(clip.predicted), f),
        ("truth", Some(clip.truth), f),
    ];
    for (r, (name, data, count)) in rows.iter().enumerate() {
        let y = 16 + r * cell_h;
        c.text(2, (y + cell_h / 2) as i64, name, [0, 0, 0]);
        if let Some(d) = data {
            for k in 0..*count {
                c.blit_chw(&d[k * n..(k + 1) * n], h, w, label + k * cell_w + 2, y + 2, SCALE);
            }
        }
    }
    c.save(path)
}

fn row(out: &mut String, name: &str, e: &Estimate) {
    let _ = writeln!(out, "| {name} | {:.4} | ± {:.4} |", e.mean, e.ci95);
}

/// `report.md`, `scores.json` and `drift.png`.
pub fn write_report(dir: &Path, file: &ScoresFile, pipeline: &Pipeline) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let s = &file.summary;
    let mut out = String::from("# mmsim run report\n\n");
    let _ = writeln!(
        out,
        "{} clips of the `{}` split of `{}`, checkpoint `{}`; metrics on the predicted frames only (the context frames are not scored), 95 % confidence intervals over clips taken as independent (clips cut with a stride shorter than their length share frames, which makes these intervals narrower than they should be).\n",
        s.clips,
        pipeline.run.split,
        pipeline.run.data.as_ref().map_or("?".into(), |p| p.display().to_string()),
        pipeline.run.checkpoint.as_ref().map_or("?".into(), |p| p.display().to_string()),
    );
    if let Some(sampler) = pipeline.enabled().find(|s| s.kind == shared_types::pipeline::ServiceKind::Sampler)
    {
        let _ = writeln!(
            out,
            "Sampler: {} with {} steps, seed {}.\n",
            sampler.sampler.name(),
            sampler.steps,
            pipeline.run.seed
        );
    }
    out.push_str("| metric | mean | 95 % CI |\n|---|---|---|\n");
    row(&mut out, "MSE ↓", &s.mse);
    row(&mut out, "PSNR ↑ (dB)", &s.psnr);
    row(&mut out, "SSIM ↑", &s.ssim);
    match &s.lpips {
        Some(l) => row(&mut out, "LPIPS ↓", l),
        None => out.push_str("| LPIPS ↓ | not computed | see the notes below |\n"),
    }
    match &s.fvd {
        Some(f) => {
            let _ = writeln!(out, "| FVD ↓ | {:.2} | one value per run |", f.fvd);
        }
        None => out.push_str("| FVD ↓ | not computed | see the notes below |\n"),
    }
    if let Some(f) = &s.fvd {
        let _ = writeln!(out, "\nFVD protocol: {} ({} clips of {} frames).", f.protocol, f.clips, f.frames);
    }
    for note in &s.notes {
        let _ = writeln!(out, "\n> {note}");
    }
    // By the set of modalities that conditioned each clip (a killed encoder shows here).
    let mut groups: std::collections::BTreeMap<String, Vec<ClipScores>> = Default::default();
    for c in &file.clips {
        groups.entry(c.scores.modalities.clone()).or_default().push(c.scores.clone());
    }
    if groups.len() > 1 {
        out.push_str(
            "\n## By modalities fused\n\n| modalities | clips | MSE | PSNR | SSIM |\n|---|---|---|---|---|\n",
        );
        for (m, clips) in &groups {
            let g = summarize(clips);
            let _ = writeln!(out, "| {m} | {} | {} | {} | {} |", g.clips, g.mse, g.psnr, g.ssim);
        }
    }
    out.push_str(
        "\n## Temporal drift (per predicted frame)\n\n| frame | MSE | PSNR | SSIM |\n|---|---|---|---|\n",
    );
    for k in 0..s.frame_mse.len() {
        let _ =
            writeln!(out, "| {} | {} | {} | {} |", k + 1, s.frame_mse[k], s.frame_psnr[k], s.frame_ssim[k]);
    }
    // Latency per stage.
    let mut stages: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for c in &file.clips {
        for (k, v) in &c.latency.stages_ms {
            stages.entry(k.clone()).or_default().push(*v);
        }
        stages.entry("end to end".into()).or_default().push(c.latency.end_to_end_ms);
        stages.entry("overhead (end to end − stage work)".into()).or_default().push(c.latency.overhead_ms);
    }
    out.push_str("\n## Latency per clip\n\n| stage | p50 ms | p99 ms |\n|---|---|---|\n");
    for (k, mut v) in stages {
        v.sort_by(|a, b| a.total_cmp(b));
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        let _ = writeln!(out, "| {k} | {:.2} | {:.2} |", q(0.5), q(0.99));
    }
    out.push_str("\n![temporal drift](drift.png)\n\nStrips (context | predicted | truth): `strips/`.\n");
    std::fs::write(dir.join("report.md"), out)?;
    std::fs::write(
        dir.join("scores.json"),
        serde_json::to_string_pretty(file).map_err(std::io::Error::other)?,
    )?;
    let series = |name: &'static str, v: &[Estimate]| Series {
        label: name,
        points: v.iter().enumerate().map(|(k, e)| ((k + 1) as f64, e.mean)).collect(),
    };
    let mut lines = vec![
        series("MSE", &s.frame_mse),
        series(
            "1 - SSIM",
            &s.frame_ssim.iter().map(|e| Estimate { mean: 1.0 - e.mean, ..*e }).collect::<Vec<_>>(),
        ),
    ];
    if let Some(l) = &s.frame_lpips {
        lines.push(series("LPIPS", l));
    }
    line_plot(&dir.join("drift.png"), "temporal drift: error per predicted frame", "frame", &lines, false)
}
