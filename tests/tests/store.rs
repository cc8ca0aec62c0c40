//! The store as researchers meet it: read from Python with numpy and scipy
//! alone (following docs/store.md), relit and exported by the coordinator.

use common::io::read_npy_f32;
use common::relight::rel_rmse;
use common::sim::SimScene;
use common::store::Store;
use e2e::{bin, python, run_ok, TempDir};
use std::path::Path;
use std::process::Command;

fn npy_rgb(path: &Path) -> Vec<[f32; 3]> {
    let (_, v) = read_npy_f32(path).unwrap();
    v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Runs `coordinator` with arguments of any string or path type.
macro_rules! coordinator {
    ($($a:expr),* $(,)?) => {
        run_ok(Command::new(bin("coordinator"))$(.arg($a))*)
    };
}

#[test]
fn python_reads_the_store_as_documented_and_relighting_agrees() {
    let dir = TempDir::new("store-py");
    let out = dir.path().join("demo");
    coordinator!(
        "demo",
        "--projector",
        "32x24",
        "--camera",
        "24x18",
        "--cameras",
        "2",
        "--out",
        &out
    );
    let store = out.join("store");
    let p = |n: &str| dir.path().join(n);
    // The coordinator's dual image (box reconstruction), all cameras and camera 0.
    coordinator!(
        "relight",
        &store,
        "--reconstruction",
        "box",
        "--out",
        p("dual.npy")
    );
    coordinator!(
        "relight",
        &store,
        "--reconstruction",
        "box",
        "--cameras",
        "0",
        "--out",
        p("dual0.npy")
    );
    coordinator!(
        "export",
        &store,
        "--camera",
        "0",
        "--format",
        "npz",
        "--out",
        p("cam0.npz")
    );
    // Python, following docs/store.md.
    run_ok(
        Command::new(python())
            .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("python/read_store.py"))
            .arg(&store)
            .arg(p("py_dual.npy"))
            .arg(p("cam0.npz"))
            .arg(p("py_dual0.npy")),
    );
    let e = rel_rmse(&npy_rgb(&p("py_dual.npy")), &npy_rgb(&p("dual.npy")));
    println!("python vs rust dual image: {e:.2e}");
    assert!(e < 1e-5, "{e}");
    let e = rel_rmse(&npy_rgb(&p("py_dual0.npy")), &npy_rgb(&p("dual0.npy")));
    println!("scipy load_npz export vs rust, camera 0: {e:.2e}");
    assert!(e < 1e-5, "{e}");

    // A point light at camera 0 is camera 0's floodlit dual image; both agree
    // with the ground truth.
    let lf = p("point.toml");
    std::fs::write(&lf, "[[light]]\nkind = \"point\"\ncamera = 0\n").unwrap();
    coordinator!(
        "relight",
        &store,
        "--light-field",
        &lf,
        "--out",
        p("point.npy")
    );
    let point = npy_rgb(&p("point.npy"));
    coordinator!(
        "relight",
        &store,
        "--cameras",
        "0",
        "--out",
        p("flood0.npy")
    );
    assert_eq!(point, npy_rgb(&p("flood0.npy")));
    let s = Store::open(&store).unwrap();
    let cfg = common::config::RigConfig::parse(&s.manifest.rig_config, Path::new("rig")).unwrap();
    let scene = SimScene::build(cfg.scene_params()).unwrap();
    let ones = vec![[1.0f32; 3]; 24 * 18];
    let truth = scene.cameras[0].apply_transpose(scene.projector(), &ones);
    let e = rel_rmse(&point, &truth);
    println!("point light at camera 0 vs truth: {e:.4}");
    assert!(e < 0.05, "{e}");

    // A swept beam writes one image per step, each lit where the truth says.
    let lf = p("beam.toml");
    std::fs::write(
        &lf,
        "[[light]]\nkind = \"beam\"\ncamera = 1\ncentre = [4.0, 9.0]\nradius_px = 3.0\nsweep_to = [20.0, 9.0]\nsteps = 3\n",
    )
    .unwrap();
    coordinator!(
        "relight",
        &store,
        "--light-field",
        &lf,
        "--out",
        p("beam.npy")
    );
    for step in 0..3 {
        let img = npy_rgb(&p(&format!("beam-{step:03}.npy")));
        let cx = 4.0 + 8.0 * step as f32;
        let light: Vec<[f32; 3]> = (0..24 * 18)
            .map(|k| {
                let (x, y) = ((k % 24) as f32 + 0.5, (k / 24) as f32 + 0.5);
                if (x - cx).powi(2) + (y - 9.0).powi(2) <= 9.0 {
                    [1.0; 3]
                } else {
                    [0.0; 3]
                }
            })
            .collect();
        let truth = scene.cameras[1].apply_transpose(scene.projector(), &light);
        let e = rel_rmse(&img, &truth);
        println!("beam step {step} vs truth: {e:.4}");
        assert!(e < 0.1, "step {step}: {e}");
    }
}

#[test]
fn a_mirror_array_camera_is_stored_as_sixteen_cameras_that_match_the_truth() {
    let dir = TempDir::new("mirror");
    let out = dir.path().join("demo");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/mirror-array-4x4.toml");
    coordinator!(
        "demo",
        "--config",
        &config,
        "--projector",
        "64x48",
        "--camera",
        "96x72",
        "--out",
        &out
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["cameras"], 16);
    assert_eq!(report["network"]["agents"], 1);
    let store = Store::open(&out.join("store")).unwrap();
    let names: Vec<&str> = store
        .manifest
        .cameras
        .iter()
        .map(|c| c.name.as_str())
        .collect();
    assert_eq!(names.len(), 16);
    assert_eq!((names[0], names[15]), ("cam0.r0c0", "cam0.r3c3"));
    assert!(store
        .manifest
        .cameras
        .iter()
        .all(|c| (c.width, c.height) == (24, 18)));
    // cam0.r1c1: the second row and column of the sensor's 4x4 grid.
    let sv = store.manifest.cameras[5].subview.clone().unwrap();
    assert_eq!((sv.camera.as_str(), sv.x, sv.y), ("cam0", 24, 18));
    let errs: Vec<f64> = report["relight_rel_rmse_per_camera"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    println!(
        "mirror array: dual {}, per view {errs:?}",
        report["dual_rel_rmse"]
    );
    assert!(errs.iter().all(|&e| e < 0.05), "{errs:?}");
    assert!(report["dual_rel_rmse"].as_f64().unwrap() < 0.05);
}
