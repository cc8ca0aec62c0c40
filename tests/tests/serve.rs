//! `coordinator serve` in a browser: headless Chromium (Debian's chromium and
//! chromedriver, driven by Selenium from the tests' venv) drags the beam across
//! a camera's view and the projector spot across the dual image; the images the
//! page showed are held against the simulated scene's ground truth for exactly
//! the light the page asked for.

use common::acquisition::Rgb;
use common::config::RigConfig;
use common::lightfield::{Light, LightField, VirtualProjector};
use common::relight::rel_rmse;
use common::sim::SimScene;
use common::store::Store;
use e2e::{bin, python_with, run_ok, wait, TempDir};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

fn floats(v: &serde_json::Value) -> Vec<Rgb> {
    let f: Vec<f32> = v
        .as_array()
        .expect("an image")
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect();
    f.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// The ground-truth dual image for the page's dual request.
fn truth_dual(scene: &SimScene, vps: &[VirtualProjector], req: &serde_json::Value) -> Vec<Rgb> {
    let lights: Vec<Light> = serde_json::from_value(req["lights"].clone()).unwrap();
    let patterns = LightField { lights }.patterns(vps, 0).unwrap();
    let p = scene.projector();
    let mut out = vec![[0.0f32; 3]; p.pixels()];
    for (cam, light) in scene.cameras.iter().zip(&patterns) {
        if let Some(l) = light {
            for (o, v) in out.iter_mut().zip(cam.apply_transpose(p, l)) {
                for k in 0..3 {
                    o[k] += v[k];
                }
            }
        }
    }
    out
}

/// The ground-truth primal view for the page's primal request (a spot).
fn truth_primal(scene: &SimScene, req: &serde_json::Value) -> Vec<Rgb> {
    let p = scene.projector();
    let pat = &req["pattern"];
    assert_eq!(pat["kind"], "spot", "{req}");
    let (x, y, r) = (
        pat["x"].as_f64().unwrap() as f32,
        pat["y"].as_f64().unwrap() as f32,
        pat["radius"].as_f64().unwrap() as f32,
    );
    let pattern: Vec<Rgb> = (0..p.pixels())
        .map(|i| {
            let (px, py) = (
                (i as u32 % p.width) as f32 + 0.5,
                (i as u32 / p.width) as f32 + 0.5,
            );
            [((px - x).powi(2) + (py - y).powi(2) <= r.max(0.5).powi(2)) as u8 as f32; 3]
        })
        .collect();
    let cam = req["camera"].as_u64().unwrap() as usize;
    scene.cameras[cam].apply(p, &pattern)
}

#[test]
fn dragging_the_light_in_the_page_changes_the_images_as_the_ground_truth_says() {
    if !Path::new("/usr/bin/chromium").exists() || !Path::new("/usr/bin/chromedriver").exists() {
        // .ci/run installs them; say so loudly rather than fail a laptop run.
        eprintln!("skipped: needs Debian's chromium and chromium-driver");
        return;
    }
    let dir = TempDir::new("serve");
    let out = dir.path().join("demo");
    run_ok(
        Command::new(bin("coordinator"))
            .args(["demo", "--scene", "plane", "--projector", "64x48"])
            .args(["--camera", "48x36", "--cameras", "2", "--out"])
            .arg(&out),
    );
    let store_dir = out.join("store");
    let store = Store::open(&store_dir).unwrap();
    let cfg = RigConfig::parse(store.latest_capture().1, &store_dir.join("manifest.json")).unwrap();
    let scene = SimScene::build(cfg.scene_params()).unwrap();
    let vps: Vec<VirtualProjector> = store.virtual_projectors();

    let mut server = Command::new(bin("coordinator"))
        .args(["serve", "--listen", "127.0.0.1:0"])
        .arg(&store_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(server.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let url = line
        .split_whitespace()
        .find(|w| w.starts_with("http://"))
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string();

    let py = python_with(&[("selenium", "selenium")]);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("python/drive_serve.py");
    let result_path = dir.path().join("page.json");
    let status = Command::new(&py)
        .arg(&script)
        .arg(&url)
        .arg(&result_path)
        .status()
        .unwrap();
    let _ = server.kill();
    let _ = wait(&mut server, Duration::from_secs(5));
    assert!(status.success(), "the browser script failed");
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&result_path).unwrap()).unwrap();
    assert_eq!(r["error_line"], "", "the page showed an error");

    // The beam: where the page put it, what it showed, against the truth there.
    let (start, after) = (&r["start"], &r["after_beam"]);
    let c0 = &start["dual_request"]["lights"][0]["centre"];
    let c1 = &after["dual_request"]["lights"][0]["centre"];
    println!(
        "beam dragged from {c0} to {c1}; dual updated {:.3} s after the drag ended",
        r["beam_update_s"].as_f64().unwrap()
    );
    let moved = (c1[0].as_f64().unwrap() - c0[0].as_f64().unwrap()).abs()
        + (c1[1].as_f64().unwrap() - c0[1].as_f64().unwrap()).abs();
    assert!(
        moved > 10.0,
        "the beam did not follow the drag: {c0} -> {c1}"
    );
    let (page0, page1) = (floats(&start["dual"]), floats(&after["dual"]));
    let truth0 = truth_dual(&scene, &vps, &start["dual_request"]);
    let truth1 = truth_dual(&scene, &vps, &after["dual_request"]);
    let (e0, e1) = (rel_rmse(&page0, &truth0), rel_rmse(&page1, &truth1));
    let change = rel_rmse(&truth0, &truth1);
    println!("dual vs truth: {e0:.4} before, {e1:.4} after; the truth changed by {change:.2}");
    assert!(e0 < 0.1 && e1 < 0.1, "{e0} {e1}");
    // The image changed as the truth did: it matches the new truth, not the old.
    assert!(change > 0.5, "{change}");
    assert!(rel_rmse(&page1, &truth0) > 5.0 * e1);
    assert_ne!(start["dual_canvas_sum"], after["dual_canvas_sum"]);

    // The projector spot: the primal view under it, against the truth.
    let spot = &r["after_spot"];
    let page = floats(&spot["primal"]);
    let truth = truth_primal(&scene, &spot["primal_request"]);
    let e = rel_rmse(&page, &truth);
    println!(
        "primal under the spot {}: {e:.4} vs truth; updated {:.3} s after the drag",
        spot["primal_request"]["pattern"],
        r["spot_update_s"].as_f64().unwrap()
    );
    assert!(e < 0.1, "{e}");
    assert_ne!(after["view_canvas_sum"], spot["view_canvas_sum"]);
}
