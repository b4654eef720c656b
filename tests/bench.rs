//! `mmsim bench`: what its rows say they measured.

use serde_json::Value;

use crate::util::Scratch;

/// Each row's `what` and its value of `key`, from a tiny `bench model` run on the CPU.
fn column(extra: &[&str], key: &str) -> Vec<(String, String)> {
    let s = Scratch::new();
    let mut args = vec!["bench", "model", "--preset", "tiny", "--device", "cpu", "--json"];
    args.extend(["--batch", "1", "--clip-steps", "1", "--train-batch", "1", "--repeats", "1"]);
    args.extend_from_slice(extra);
    let out = s.cmd(&args).output().unwrap();
    assert!(out.status.success(), "bench failed: {}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<Value> = serde_json::from_slice(&out.stdout).expect("a JSON array of rows");
    let text = |v: &Value| v.as_str().map_or_else(|| v.to_string(), String::from);
    rows.iter().map(|r| (r["what"].as_str().unwrap().into(), text(&r[key]))).collect()
}

#[test]
fn a_compute_flag_applies_to_the_sampling_rows_and_the_training_step() {
    let rows = column(&["--compute", "bf16"], "compute");
    let what: Vec<&str> = rows.iter().map(|(w, _)| w.as_str()).collect();
    assert_eq!(what, ["denoise", "clip@1", "train step"]);
    assert!(rows.iter().all(|(_, c)| c == "bf16"), "{rows:?}");
    // Without it each phase takes the device's default: f32 for both on the CPU.
    assert!(column(&[], "compute").iter().all(|(_, c)| c == "f32"));
}

#[test]
fn an_attention_flag_applies_to_every_row() {
    let rows = column(&["--attention", "naive"], "attention");
    assert_eq!(rows.len(), 3, "{rows:?}");
    assert!(rows.iter().all(|(_, a)| a == "naive"), "{rows:?}");
    assert!(column(&[], "attention").iter().all(|(_, a)| a == "module"));
}

#[test]
fn a_split_k_flag_reaches_the_training_step() {
    // The im2col convolutions split too, so the tiny model's training step runs every split path.
    let args = ["--split-k", "64", "--split-k-dense", "32", "--conv", "gemm"];
    for (key, rows) in [("split_k", "64"), ("split_k_dense", "32")] {
        let column = column(&args, key);
        assert_eq!(column.len(), 3, "{column:?}");
        assert!(column.iter().all(|(_, k)| k == rows), "{key}: {column:?}");
    }
    assert!(column(&[], "split_k").iter().all(|(_, k)| k == "0"), "the CPU does not split");
}

/// `scripts/gpu-bench.sh pick` takes the fastest kernels of a call's sweeps from `bench ops`
/// rows as this crate writes them, and leaves out an attention that is fast and wrong.
#[test]
fn the_kernel_pick_takes_the_fastest_attention_that_agrees_with_the_naive_one() {
    use services::bench::ops::Row;
    let s = Scratch::new();
    let row = |op: &str, variant: &str, ms: f64, gap: Option<f64>| Row {
        op: op.into(),
        shape: "[12,4,1024,64]".into(),
        variant: variant.into(),
        ms,
        tflops: 1.0,
        max_abs_difference: gap,
    };
    let attention = |kernel: &str, ms: f64, f32_gap: Option<f64>, bf16_gap: f64| {
        let rows = [
            row("attention", "burn F32", ms, f32_gap),
            row("attention", "naive F32", 1.0, None),
            row("attention", "burn Bf16", ms, Some(bf16_gap)),
            row("attention", "naive Bf16", 1.0, None),
        ];
        s.write(&format!("{kernel}-attention.json"), &serde_json::to_string_pretty(&rows).unwrap());
    };
    attention("fallback", 14.0, Some(0.001), 0.03);
    attention("unit", 6.0, Some(0.002), 0.05);
    // Fastest, but its f32 rows compute something else; the next has no difference at all (NaN
    // is written as null).
    attention("blackbox_accelerated_4_planes_p_1-1", 1.0, Some(0.4), 0.05);
    attention("blackbox_accelerated_8_planes_p_1-1", 0.5, None, 0.05);
    for (kernel, ms) in [("fused_simple_Cmma", 3.0), ("fused_simple_Mma", 2.0)] {
        let rows = [row("matmul", "Bf16", ms, None)];
        s.write(&format!("{kernel}-products.json"), &serde_json::to_string_pretty(&rows).unwrap());
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../bench/pick_kernels.py");
    let out = std::process::Command::new("python3").arg(script).arg(s.path("")).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}{}", String::from_utf8_lossy(&out.stderr));
    let picks: Vec<&str> = text.lines().filter(|l| !l.starts_with('#')).collect();
    assert_eq!(picks, ["MMSIM_ATTENTION=unit", "MMSIM_FUSED_MATMUL=fused_simple_Mma"], "{text}");
    assert_eq!(text.matches(": left out").count(), 2, "{text}");
}

/// `mmsim bench pipeline` runs the default process set and reports each stage, the end-to-end
/// time, the overhead and the hops that make it up, over the clips it was asked for.
#[test]
fn the_pipeline_bench_reports_every_stage_and_an_overhead_inside_the_end_to_end_time() {
    let s = Scratch::new();
    let pipeline = concat!(env!("CARGO_MANIFEST_DIR"), "/../pipeline.toml");
    let args = ["bench", "pipeline", pipeline, "--preset", "tiny", "--clips", "2", "--steps", "2", "--json"];
    let out = s.cmd(&args).output().unwrap();
    assert!(out.status.success(), "bench failed: {}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<Value> = serde_json::from_slice(&out.stdout).expect("a JSON array of rows");
    let p50 = |stage: &str| {
        let row =
            rows.iter().find(|r| r["stage"] == stage).unwrap_or_else(|| panic!("no `{stage}` row: {rows:?}"));
        row["p50_ms"].as_f64().unwrap()
    };
    for r in &rows {
        assert_eq!((r["preset"].as_str(), r["clips"].as_u64()), (Some("tiny"), Some(2)), "{r}");
        let (a, b) = (r["p50_ms"].as_f64().unwrap(), r["p99_ms"].as_f64().unwrap());
        assert!((0.0..=b).contains(&a), "p50 over p99: {r}");
    }
    let stages = ["ingest", "encoder", "fusion", "sampler", "scorer"];
    let end_to_end = p50("end_to_end");
    assert!(stages.iter().all(|s| p50(s) > 0.0 && p50(s) < end_to_end), "{rows:?}");
    assert!(p50("overhead") < end_to_end - p50("sampler"), "{rows:?}");
    // One hop into each stage after the first, and none out of the scorer.
    let hops: Vec<&str> = rows.iter().filter_map(|r| r["stage"].as_str()?.strip_prefix("hop ")).collect();
    assert_eq!(hops.len(), 4, "{hops:?}");
    assert!(hops.iter().all(|h| !h.starts_with("scorer")), "{hops:?}");
}

/// `bench transport` measures each transport at each payload size, with ordered percentiles:
/// a transport that fails to deliver (or a peer process that never starts) ends the command
/// with an error instead.
#[test]
fn the_transport_bench_measures_every_transport_at_every_size() {
    let s = Scratch::new();
    let out =
        s.cmd(&["bench", "transport", "--samples", "40", "--messages", "40", "--json"]).output().unwrap();
    assert!(out.status.success(), "bench failed: {}", String::from_utf8_lossy(&out.stderr));
    let rows: Vec<Value> = serde_json::from_slice(&out.stdout).expect("a JSON array of rows");
    let mut seen = std::collections::BTreeMap::<String, Vec<u64>>::new();
    for r in &rows {
        let f = |k: &str| r[k].as_f64().unwrap_or_else(|| panic!("{k} in {r}"));
        assert!(0.0 < f("p50_us") && f("p50_us") <= f("p99_us") && f("p99_us") <= f("p999_us"), "{r}");
        assert!(f("msgs_per_s") > 0.0, "{r}");
        seen.entry(r["transport"].as_str().unwrap().into()).or_default().push(r["bytes"].as_u64().unwrap());
    }
    let names: Vec<&str> = seen.keys().map(String::as_str).collect();
    assert_eq!(names, ["iceoryx2", "iceoryx2-bare", "unix-socket"], "{rows:?}");
    for sizes in seen.values() {
        assert_eq!(sizes, &[1024, 65536, 1 << 20, 4 << 20], "{rows:?}");
    }
}
