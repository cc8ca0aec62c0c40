//! End-to-end: the `coordinator demo` binary, as a user runs it.

use std::path::PathBuf;
use std::process::Command;

fn out_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("dp-demo-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn report(out: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(out.join("report.json")).expect("report.json written");
    serde_json::from_str(&text).expect("report.json is JSON")
}

/// Runs the demo with `--out` relative to its working directory, as the
/// README's first command does.
fn demo(args: &[&str], out: &std::path::Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .current_dir(out.parent().expect("a directory"))
        .arg("demo")
        .arg("--out")
        .arg(out.file_name().expect("a name"))
        .args(args)
        .output()
        .expect("run coordinator")
}

#[test]
fn demo_writes_images_and_a_report_that_matches_the_truth() {
    let out = out_dir("small");
    let o = demo(
        &[
            "--projector",
            "64x48",
            "--camera",
            "48x36",
            "--cameras",
            "2",
            "--scene",
            "plane",
        ],
        &out,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "dual.png",
        "dual.exr",
        "dual.npy",
        "dual_truth.png",
        "primal.png",
        "relit.png",
        "report.json",
    ] {
        assert!(out.join(f).is_file(), "missing {f}");
    }
    let r = report(&out);
    for key in [
        "scene",
        "algorithm",
        "projector",
        "camera",
        "cameras",
        "levels",
        "patterns",
        "frames",
        "nnz",
        "brute_force_patterns",
        "dual_rel_rmse",
        "relight_rel_rmse",
        "energy_ratio",
        "wall_s",
    ] {
        assert!(r.get(key).is_some(), "report lacks {key}");
    }
    assert_eq!(r["scene"], "plane");
    assert_eq!(r["algorithm"], "hierarchical");
    assert_eq!(r["projector"], serde_json::json!([64, 48]));
    assert_eq!(r["cameras"], 2);
    assert_eq!(r["brute_force_patterns"], 64 * 48);
    assert!(r["patterns"].as_u64().unwrap() < 64 * 48);
    assert!(
        r["dual_rel_rmse"].as_f64().unwrap() < 0.05,
        "{}",
        r["dual_rel_rmse"]
    );
    assert!((r["energy_ratio"].as_f64().unwrap() - 1.0).abs() < 0.03);
    // The dual image on disk is the documented float32 H x W x 3 npy.
    let npy = std::fs::read(out.join("dual.npy")).unwrap();
    assert_eq!(&npy[..6], b"\x93NUMPY");
    let header = String::from_utf8_lossy(&npy[10..80]).to_string();
    assert!(
        header.contains("'<f4'") && header.contains("(48, 64, 3)"),
        "{header}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn demo_compares_every_scheme() {
    let out = out_dir("all");
    let o = demo(
        &[
            "--projector",
            "32x24",
            "--camera",
            "32x24",
            "--cameras",
            "1",
            "--scene",
            "plane",
            "--scheme",
            "all",
        ],
        &out,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r = report(&out);
    let mut names = vec![r["algorithm"].as_str().unwrap().to_string()];
    for c in r["compare"].as_array().unwrap() {
        names.push(c["algorithm"].as_str().unwrap().to_string());
        assert!(c["dual_rel_rmse"].as_f64().unwrap() < 0.05, "{c}");
    }
    assert_eq!(
        names,
        ["brute-force", "fixed-blocks", "adaptive", "hierarchical"]
    );
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bad_options_and_configs_get_clear_errors() {
    let out = out_dir("bad");
    let o = demo(&["--scheme", "nonsense"], &out);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--scheme 'nonsense'"));
    let cfg = std::env::temp_dir().join(format!("dp-bad-{}.toml", std::process::id()));
    let text =
        include_str!("../../configs/demo.toml").replace("dark_repeats = 2", "dark_repeats = 0");
    std::fs::write(&cfg, text).unwrap();
    let o = demo(&["--config", cfg.to_str().unwrap()], &out);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success());
    assert!(
        err.contains(cfg.to_str().unwrap())
            && err.contains("capture")
            && err.contains("dark_repeats"),
        "{err}"
    );
    let _ = std::fs::remove_file(&cfg);
}

#[test]
fn bench_prints_the_codec_figures_and_their_verdict_and_writes_bench_json_and_md() {
    let out = out_dir("bench");
    let o = Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .args(["bench", "--only", "codec", "--out"])
        .arg(&out)
        .output()
        .expect("run coordinator bench");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(table.contains("bytes per RGB entry"), "{table}");
    let b: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap()).unwrap();
    let c = &b["codec"];
    // f16 values alone are 6 bytes per entry before zstd: the codec must compress.
    let bpe = c["bytes_per_entry"].as_f64().unwrap();
    assert!(bpe > 1.0 && bpe < 8.0, "{c}");
    assert!(c["entries"].as_u64().unwrap() > 1000, "{c}");
    // The closing table: one row, the codec's, judged from the figures the
    // JSON holds, printed and written as bench.md.
    let t = b["targets"].as_array().unwrap();
    assert_eq!(t.len(), 1, "{t:?}");
    let met = bpe <= 4.5 && c["encode_mb_per_s"].as_f64().unwrap() >= 500.0;
    assert_eq!(t[0]["verdict"], if met { "met" } else { "missed" }, "{t:?}");
    let md = std::fs::read_to_string(out.join("bench.md")).unwrap();
    assert!(md.starts_with("targets (machine: "), "{md}");
    assert!(md.contains("| column codec, "), "{md}");
    assert!(
        table.contains(&md),
        "the printed table is bench.md:\n{table}"
    );
    let _ = std::fs::remove_dir_all(&out);
}

/// A section, scene or scheme the bench does not have stops it at once,
/// naming the input and what it could have been: before 2026-12-24 a typo
/// ran nothing and wrote an empty table.
#[test]
fn a_bench_section_scene_or_scheme_that_does_not_exist_is_named() {
    let out = out_dir("bench-unknown");
    for (args, named, listed) in [
        (&["--only", "codec,codex"][..], "codex", "orchestration"),
        (
            &["--only", "frames", "--scenes", "plane,planes"][..],
            "planes",
            "diffuse-box",
        ),
        (
            &["--only", "frames", "--schemes", "paper: ,dsatr"][..],
            "\"dsatr\"",
            "fixed-blocks",
        ),
    ] {
        let o = Command::new(env!("CARGO_BIN_EXE_coordinator"))
            .arg("bench")
            .args(args)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run coordinator bench");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}: {err}");
        assert!(
            err.contains(named) && err.contains(listed),
            "{args:?}: {err}"
        );
        assert!(!out.join("bench.json").exists(), "{args:?} wrote a bench");
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_bench_parameter_out_of_range_is_named() {
    let out = out_dir("bench-bad");
    let o = Command::new(env!("CARGO_BIN_EXE_coordinator"))
        .args(["bench", "--only", "frames", "--best-sigmas", "0", "--out"])
        .arg(&out)
        .output()
        .expect("run coordinator bench");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("--best-sigmas 0 must be a positive number"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&out);
}
