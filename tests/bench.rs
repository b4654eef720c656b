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
