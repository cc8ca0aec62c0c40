//! Whole captures of simulated scenes, checked against the ground truth.

use common::acquisition::{Rgb, Scheme};
use common::capture::{
    capture_in_process, evaluate, Capture, CaptureEvent, CaptureSettings, Evaluation,
};
use common::colouring::Colouring;
use common::geometry::{BlockGrid, ProjectorSize};
use common::hdr::Bracket;
use common::pattern::Pattern;
use common::relight::{self, Reconstruction};
use common::sim::{
    CameraPose, Region, SceneKind, SceneParams, SensorModel, SimCamera, SimCameraSpec, SimScene,
};
use std::sync::Arc;

fn scene(
    kind: SceneKind,
    projector: (u32, u32),
    camera: (u32, u32),
    cameras: usize,
    seed: u64,
) -> Arc<SimScene> {
    Arc::new(
        SimScene::build(SceneParams {
            kind,
            seed,
            projector: ProjectorSize::new(projector.0, projector.1),
            cameras: (0..cameras)
                .map(|i| SimCameraSpec {
                    width: camera.0,
                    height: camera.1,
                    pose: CameraPose::ring(cameras, i),
                })
                .collect(),
            psf_sigma_px: 0.8,
            projector_dark_level: 0.002,
            transport_files: vec![],
        })
        .unwrap(),
    )
}

fn bracket() -> Bracket {
    Bracket {
        exposures_us: vec![1000, 4000, 16000, 64000],
        gain: 1.0,
    }
}

/// The paper's hierarchical rule: a threshold alone (Appendix B).
fn paper_hierarchical() -> Scheme {
    Scheme::Hierarchical {
        colouring: Colouring::Dsatur,
        subdivide_above: 12.0,
        min_share: 0.0,
        concentration: 0.0,
    }
}

fn run(
    scene: &Arc<SimScene>,
    scheme: Scheme,
    observer: &mut dyn FnMut(CaptureEvent),
) -> (Capture, Evaluation) {
    run_with(scene, scheme, bracket(), observer)
}

fn run_with(
    scene: &Arc<SimScene>,
    scheme: Scheme,
    bracket: Bracket,
    observer: &mut dyn FnMut(CaptureEvent),
) -> (Capture, Evaluation) {
    let mut cams: Vec<SimCamera> = (0..scene.cameras.len())
        .map(|i| SimCamera::new(scene.clone(), i, SensorModel::default(), 500 + i as u64))
        .collect();
    let capture = capture_in_process(&mut cams, &CaptureSettings::new(scheme, bracket), observer);
    let eval = evaluate(scene, &capture.transport, Reconstruction::Bicubic, 8, 9);
    (capture, eval)
}

#[test]
fn plane_256_hierarchical_is_accurate_with_under_one_percent_of_brute_force_patterns() {
    let s = scene(SceneKind::Plane, (256, 256), (256, 256), 1, 3);
    let (c, e) = run(&s, paper_hierarchical(), &mut |_| {});
    println!(
        "plane 256: {} patterns, dual {:.4}, relight {:.4}, energy {:.4}",
        c.stats.patterns, e.dual_rel_rmse, e.relight_rel_rmse, e.energy_ratio
    );
    assert!(e.dual_rel_rmse <= 0.01, "dual_rel_rmse {}", e.dual_rel_rmse);
    assert!(
        c.stats.patterns as f64 <= 0.01 * 65536.0,
        "{} patterns",
        c.stats.patterns
    );
    assert!((e.energy_ratio - 1.0).abs() < 0.01);
    // The default rule (smoothness on) meets the same targets.
    let (c, e) = run(&s, Scheme::from_name("hierarchical").unwrap(), &mut |_| {});
    println!(
        "plane 256, default rule: {} patterns, dual {:.4}",
        c.stats.patterns, e.dual_rel_rmse
    );
    assert!(e.dual_rel_rmse <= 0.01 && c.stats.patterns as f64 <= 0.01 * 65536.0);
}

#[test]
fn frames_grow_logarithmically_with_projector_resolution() {
    let mut patterns = Vec::new();
    for n in [64u32, 128, 256] {
        let s = scene(SceneKind::Plane, (n, n), (n, n), 1, 3);
        let (c, e) = run(&s, paper_hierarchical(), &mut |_| {});
        println!(
            "plane {n}: {} patterns, dual {:.4}",
            c.stats.patterns, e.dual_rel_rmse
        );
        assert!(e.dual_rel_rmse < 0.02);
        patterns.push(c.stats.patterns as i64);
    }
    // 4x the pixels adds one quad-tree level: a bounded number of frames, not 4x.
    let steps = [patterns[1] - patterns[0], patterns[2] - patterns[1]];
    assert!(
        steps.iter().all(|&d| (0..=60).contains(&d)),
        "patterns {patterns:?}"
    );
    assert!(patterns[2] < 2 * patterns[0], "patterns {patterns:?}");
}

#[test]
fn diffuse_box_hierarchical_keeps_the_energy_that_plain_adaptive_loses() {
    let s = scene(SceneKind::DiffuseBox, (64, 48), (64, 48), 1, 5);
    let hier = Scheme::from_name("hierarchical").unwrap();
    let (_, eh) = run(&s, hier, &mut |_| {});
    let (_, ea) = run(
        &s,
        Scheme::Adaptive {
            colouring: Colouring::Dsatur,
        },
        &mut |_| {},
    );
    println!(
        "diffuse-box energy: hierarchical {:.4}, adaptive {:.4}",
        eh.energy_ratio, ea.energy_ratio
    );
    assert!(
        (eh.energy_ratio - 1.0).abs() <= 0.03,
        "hierarchical energy {}",
        eh.energy_ratio
    );
    assert!(
        ea.energy_ratio < eh.energy_ratio - 0.04,
        "adaptive {} vs hierarchical {}",
        ea.energy_ratio,
        eh.energy_ratio
    );
}

#[test]
fn mirror_and_caustic_regions_are_recovered() {
    let s = scene(SceneKind::MirrorCaustic, (128, 96), (128, 96), 1, 2);
    let (c, e) = run(&s, Scheme::from_name("hierarchical").unwrap(), &mut |_| {});
    println!(
        "mirror-caustic: {} patterns, dual {:.4}, regions {:?}",
        c.stats.patterns, e.dual_rel_rmse, e.relight_rel_rmse_per_region
    );
    let region = |r: Region| {
        e.relight_rel_rmse_per_region
            .iter()
            .find(|x| x.0 == r)
            .expect("region present")
            .1
    };
    assert!(
        region(Region::Mirror) < 0.05,
        "mirror {}",
        region(Region::Mirror)
    );
    assert!(
        region(Region::Caustic) < 0.05,
        "caustic {}",
        region(Region::Caustic)
    );
    assert!(region(Region::Floor) < 0.03);
    assert!(e.dual_rel_rmse < 0.05);
}

/// Four cameras share the projector: no frame lights two blocks that any camera
/// pixel receives significant light from (ground truth), and each camera keeps
/// its accuracy.
#[test]
fn four_cameras_respect_each_others_conflicts() {
    let s = scene(SceneKind::MirrorCaustic, (48, 32), (40, 30), 4, 4);
    let p = s.projector();
    let mut plans = Vec::new();
    let (c, e) = run(&s, paper_hierarchical(), &mut |ev| {
        if let CaptureEvent::LevelPlanned { plan } = ev {
            plans.push(plan.clone());
        }
    });
    println!(
        "4 cameras: {} patterns, per camera {:?}",
        c.stats.patterns, e.relight_rel_rmse_per_camera
    );
    for err in &e.relight_rel_rmse_per_camera {
        assert!(*err < 0.03, "camera error {err}");
    }
    // Significant = twice the pixel's storing threshold: such a block's
    // ancestors were all subdivided, so it is a candidate of the pixel.
    let mut raster = vec![0u8; p.pixels()];
    for plan in &plans {
        for frame in &plan.frames {
            let Pattern::Blocks { grid, ids } = frame else {
                panic!()
            };
            let mut strong: Vec<Vec<u32>> =
                s.cameras.iter().map(|cam| vec![0; cam.pixels()]).collect();
            for &id in ids {
                raster.fill(0);
                Pattern::Blocks {
                    grid: *grid,
                    ids: vec![id],
                }
                .rasterize(p, &mut raster);
                let light: Vec<Rgb> = raster.iter().map(|&v| [v as f32; 3]).collect();
                for (ci, cam) in s.cameras.iter().enumerate() {
                    let img = cam.apply(p, &light);
                    for (k, v) in img.iter().enumerate() {
                        let threshold = 2.0 * 12.0 * c.floors[ci][k];
                        if v[0].max(v[1]).max(v[2]) > threshold {
                            strong[ci][k] += 1;
                        }
                    }
                }
            }
            for (ci, cam) in strong.iter().enumerate() {
                let worst = cam.iter().max().unwrap();
                assert!(
                    *worst <= 1,
                    "level {} ({grid:?}): camera {ci} pixel sees {worst} lit blocks",
                    plan.index
                );
            }
        }
    }
}

/// Fixed block scan: a label bit read wrongly by many pixels is corrected by the
/// Hamming code, and T equals the undisturbed capture's.
#[test]
fn fixed_block_labels_survive_a_flipped_bit() {
    let s = scene(SceneKind::Plane, (64, 48), (64, 48), 1, 8);
    let scheme = Scheme::FixedBlocks { block: 8 };
    let (clean, ec) = run(&s, scheme.clone(), &mut |_| {});
    // The pixel's floodlit value: a label bit reads 1 above half of it.
    let flood = s.cameras[0].apply(s.projector(), &vec![[1.0; 3]; s.projector().pixels()]);
    let mut flipped = 0usize;
    let (noisy, en) = run(&s, scheme, &mut |ev| {
        if let CaptureEvent::Measured {
            plan, frame, image, ..
        } = ev
        {
            // Bit 2 of every grid: each pixel of the left half reads it inverted
            // (reading r of the floodlit value becomes 1 - r, lit <-> dark).
            if let Pattern::LabelBit { bit: 2, .. } = &plan.frames[frame] {
                let w = 64;
                for (k, v) in image.iter_mut().enumerate() {
                    if k % w < w / 2 {
                        *v = [0, 1, 2].map(|c| flood[k][c] - v[c]);
                        flipped += 1;
                    }
                }
            }
        }
    });
    assert!(flipped > 0);
    println!(
        "fixed blocks: clean dual {:.4}, with a flipped bit {:.4}",
        ec.dual_rel_rmse, en.dual_rel_rmse
    );
    assert!(ec.dual_rel_rmse < 0.02);
    assert!(
        (en.dual_rel_rmse - ec.dual_rel_rmse).abs() < 0.002,
        "{} vs {}",
        en.dual_rel_rmse,
        ec.dual_rel_rmse
    );
    assert!((en.relight_rel_rmse - ec.relight_rel_rmse).abs() < 0.002);
    let nnz = (clean.transport.nnz() as f64, noisy.transport.nnz() as f64);
    assert!((nnz.0 - nnz.1).abs() < 0.01 * nnz.0, "nnz {nnz:?}");
}

/// The paper's Figure 4: a single-pixel camera (a photo-resistor) and a brute-force
/// scan of 3 x 3 squares give a dual photograph, box-filtered over each square.
#[test]
fn photo_resistor_dual_photograph() {
    let s = scene(SceneKind::Plane, (48, 36), (1, 1), 1, 6);
    // The sensor sees the whole scene: short exposures, or even the projector's
    // dark level saturates it.
    let short = Bracket {
        exposures_us: vec![2, 8, 32, 128],
        gain: 1.0,
    };
    let (c, _) = run_with(&s, Scheme::BruteForce { square: 3 }, short, &mut |_| {});
    assert_eq!(c.stats.patterns, 16 * 12 + 2);
    let p = s.projector();
    let dual = relight::dual_of_ones(&c.transport, Reconstruction::Bicubic);
    let truth = s.dual_of_ones();
    // Box-filter the truth over the same squares.
    let grid = BlockGrid::Square { size: 3 };
    let mut boxed = vec![[0.0f32; 3]; p.pixels()];
    for id in 0..grid.id_count(p) as u32 {
        let r = grid.rect(id, p);
        let mut sum = [0.0f32; 3];
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                let v = truth[(y * p.width + x) as usize];
                (0..3).for_each(|ch| sum[ch] += v[ch]);
            }
        }
        for y in r.y0..r.y1 {
            for x in r.x0..r.x1 {
                boxed[(y * p.width + x) as usize] = sum.map(|v| v / r.area() as f32);
            }
        }
    }
    let err = relight::rel_rmse(&dual, &boxed);
    println!("photo-resistor: dual vs box-filtered truth {err:.4}");
    assert!(err < 0.02, "{err}");
}

/// A scene loaded from a dense transport file is the file's transport, and a
/// capture of it is measured against the file's values.
#[test]
fn a_transport_file_scene_is_its_file() {
    let s = scene(SceneKind::MirrorCaustic, (24, 18), (12, 9), 1, 3);
    let p = s.projector();
    let cam = &s.cameras[0];
    let mut dense = vec![0f32; cam.pixels() * p.pixels() * 3];
    for k in 0..cam.pixels() {
        for (j, v) in cam.row(p, k) {
            for c in 0..3 {
                dense[(k * p.pixels() + j as usize) * 3 + c] = v[c];
            }
        }
    }
    let dir = std::env::temp_dir().join(format!("dp-file-scene-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("cam0.npy");
    common::io::write_npy_f32(&path, &[cam.pixels(), p.pixels(), 3], &dense).unwrap();
    let mut params = s.params.clone();
    params.kind = SceneKind::File;
    params.transport_files = vec![path.clone()];
    let fs = Arc::new(SimScene::build(params.clone()).unwrap());
    let mut rng = common::sim::Rng::new(4);
    let pat: Vec<Rgb> = (0..p.pixels())
        .map(|_| [rng.uniform(), rng.uniform(), rng.uniform()])
        .collect();
    let (a, b) = (cam.apply(p, &pat), fs.cameras[0].apply(p, &pat));
    assert!(relight::rel_rmse(&b, &a) < 1e-5);
    let (_, e) = run(&fs, Scheme::from_name("hierarchical").unwrap(), &mut |_| {});
    println!(
        "file scene: dual {:.4} relight {:.4}",
        e.dual_rel_rmse, e.relight_rel_rmse
    );
    assert!(e.relight_rel_rmse < 0.05 && e.dual_rel_rmse < 0.05, "{e:?}");
    // A file of the wrong shape is refused, naming the file and both shapes.
    params.cameras[0].width = 10;
    let err = SimScene::build(params).unwrap_err();
    assert!(
        err.contains("cam0.npy") && err.contains("(90, 432, 3)"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A sensor with a gamma response: recovering the response from the floodlit
/// bracket (Debevec-Malik) gives the linear sensor's accuracy; assuming a linear
/// sensor does not.
#[test]
fn a_non_linear_sensor_is_linearised_by_a_recovered_response() {
    use common::capture::ResponseMode;
    let s = scene(SceneKind::Plane, (64, 48), (64, 48), 1, 12);
    let sensor = SensorModel {
        gamma: 2.2,
        ..SensorModel::default()
    };
    let run = |mode: ResponseMode, seed: u64| {
        let mut cams = vec![SimCamera::new(s.clone(), 0, sensor.clone(), seed)];
        let mut settings =
            CaptureSettings::new(Scheme::from_name("hierarchical").unwrap(), bracket());
        settings.response = mode;
        let c = capture_in_process(&mut cams, &settings, &mut |_| {});
        let e = evaluate(&s, &c.transport, Reconstruction::Bicubic, 4, 9);
        println!(
            "gamma 2.2, {mode:?}, noise seed {seed}: relight {:.4}, energy {:.4}",
            e.relight_rel_rmse, e.energy_ratio
        );
        e
    };
    // The curve comes from one floodlit bracket, so its scale error depends on
    // the noise: 1.4% to 11% over seeds 60 to 83. Hold the median of four
    // draws; seed 75's curve had turned upwards below its data and mapped
    // black above saturation (relight error 1e33) before the low end followed
    // a power law and the curve was kept monotone.
    let mut recovered: Vec<_> = [75, 77, 78, 79]
        .iter()
        .map(|&sd| run(ResponseMode::Recover, sd))
        .collect();
    recovered.sort_by(|a, b| a.relight_rel_rmse.total_cmp(&b.relight_rel_rmse));
    let median = &recovered[2];
    assert!(median.relight_rel_rmse < 0.1, "recovered: {median:?}");
    assert!(
        recovered
            .iter()
            .all(|e| e.relight_rel_rmse < 0.15 && (e.energy_ratio - 1.0).abs() < 0.1),
        "recovered: {recovered:?}"
    );
    // Assumed linear, the sensor's values are wrong by the curve: 0.38 (5.2x
    // the median) with each level's values as measured, 0.33 (4.4x) when the
    // levels are combined (each block's measurement then holds its children
    // to their sum, which takes out part of the curve's error between them).
    let linear = run(ResponseMode::Linear, 77);
    assert!(linear.relight_rel_rmse > 3.0 * median.relight_rel_rmse);
}

/// Energy renormalisation (Section 3.4) makes each pixel's entries add up to its
/// floodlit measurement.
#[test]
fn renormalisation_matches_the_floodlit_frame() {
    let s = scene(SceneKind::MirrorCaustic, (48, 36), (32, 24), 1, 13);
    let mut cams = vec![SimCamera::new(s.clone(), 0, SensorModel::default(), 5)];
    let mut settings = CaptureSettings::new(Scheme::from_name("hierarchical").unwrap(), bracket());
    settings.renormalise = true;
    let c = capture_in_process(&mut cams, &settings, &mut |_| {});
    let cam = &c.transport.cameras[0];
    let mut sums = vec![[0.0f64; 3]; cam.pixels()];
    for l in &cam.levels {
        for (k, v) in l.pixels.iter().zip(&l.values) {
            (0..3).for_each(|ch| sums[*k as usize][ch] += v[ch] as f64);
        }
    }
    let mut checked = 0;
    for (k, f) in c.flood[0].iter().enumerate() {
        if sums[k][1] > 0.0 && f[1] > 0.0 {
            assert!(
                (sums[k][1] - f[1] as f64).abs() < 1e-3 * f[1] as f64,
                "pixel {k}: {} vs {}",
                sums[k][1],
                f[1]
            );
            checked += 1;
        }
    }
    assert!(checked > cam.pixels() / 4);
    let e = evaluate(&s, &c.transport, Reconstruction::Bicubic, 4, 9);
    assert!(e.relight_rel_rmse < 0.05, "{e:?}");
}

fn run_settings(
    scene: &Arc<SimScene>,
    settings: &CaptureSettings,
    observer: &mut dyn FnMut(CaptureEvent),
) -> (Capture, Evaluation) {
    let mut cams: Vec<SimCamera> = (0..scene.cameras.len())
        .map(|i| SimCamera::new(scene.clone(), i, SensorModel::default(), 500 + i as u64))
        .collect();
    let capture = capture_in_process(&mut cams, settings, observer);
    let eval = evaluate(scene, &capture.transport, Reconstruction::Bicubic, 8, 9);
    (capture, eval)
}

/// No child block is brighter than its parent (light is additive): every
/// block a tracker subdivides reports a brightest value at most its parent's,
/// up to the noise of two measurements. This is what the bracket planner
/// relies on; checked on the measured summaries of a scene with mirror paths.
#[test]
fn a_subdivided_block_is_never_brighter_than_its_parent() {
    use common::geometry::quad;
    let s = scene(SceneKind::MirrorCaustic, (64, 48), (48, 36), 2, 3);
    let settings = CaptureSettings::new(Scheme::from_name("adaptive").unwrap(), bracket());
    let mut parents: Option<Vec<common::acquisition::LevelSummary>> = None;
    let mut checked = 0;
    let (c, _) = run_settings(&s, &settings, &mut |ev| {
        if let CaptureEvent::LevelDone { summaries, .. } = ev {
            for (cam, now) in summaries.iter().enumerate() {
                let (Some(prev), Some(BlockGrid::Quad { level })) = (&parents, now.grid) else {
                    continue;
                };
                let prev = &prev[cam];
                assert_eq!(now.brightest.len(), now.subdivided.len());
                for (&b, &v) in now.subdivided.iter().zip(&now.brightest) {
                    let up = quad::parent(level, b);
                    let i = prev.subdivided.binary_search(&up).unwrap_or_else(|_| {
                        panic!("camera {cam}: block {b} at level {level} has a parent {up} nobody subdivided")
                    });
                    let bound = prev.brightest[i];
                    assert!(
                        v <= 1.1 * bound + 1e-3,
                        "camera {cam}: block {b} at level {level} measured {v}, its parent {bound}"
                    );
                    checked += 1;
                }
            }
            parents = Some(summaries.to_vec());
        }
    });
    assert!(
        c.stats.levels.len() >= 4 && checked > 1000,
        "{checked} blocks checked"
    );
}

/// Brackets planned per frame take fewer exposures than the whole calibrated
/// bracket and measure T as well (against the ground truth), and their
/// predictions hold: no frame saturates at its shortest exposure. (On this
/// scene the saving is small, 4%: most frames light some block on a direct
/// or mirror path, as bright as the floodlit frame.) A bracket planned too
/// short (a margin far below 1 predicts every frame dim) saturates: those
/// cameras' frames are taken again with every calibrated exposure, and T is
/// as good as with the whole bracket.
#[test]
fn planned_brackets_take_fewer_exposures_and_frames_brighter_than_planned_are_taken_again() {
    let s = scene(SceneKind::MirrorCaustic, (64, 48), (48, 36), 2, 3);
    let scheme = Scheme::from_name("hierarchical").unwrap();
    let mut settings = CaptureSettings::new(scheme, bracket());
    settings.plan_brackets = false;
    let (whole, ew) = run_settings(&s, &settings, &mut |_| {});
    settings.plan_brackets = true;
    let (planned, ep) = run_settings(&s, &settings, &mut |_| {});
    settings.bracket_margin = 1e-4;
    let (short, es) = run_settings(&s, &settings, &mut |_| {});
    for (name, c, e) in [
        ("whole bracket", &whole, &ew),
        ("planned", &planned, &ep),
        ("planned too short", &short, &es),
    ] {
        println!(
            "{name}: {} patterns, {} frames, {} retaken, dual {:.4}, relight {:.4}",
            c.stats.patterns,
            c.stats.frames,
            c.stats.bracket_retakes,
            e.dual_rel_rmse,
            e.relight_rel_rmse
        );
        assert_eq!(
            c.stats.patterns, whole.stats.patterns,
            "{name}: the same levels and frames"
        );
        assert!(e.dual_rel_rmse <= 1.05 * ew.dual_rel_rmse + 1e-3, "{name}");
        assert!(
            e.relight_rel_rmse <= 1.05 * ew.relight_rel_rmse + 1e-3,
            "{name}"
        );
    }
    assert!(
        planned.stats.frames < whole.stats.frames,
        "{} frames planned, {} with the whole bracket",
        planned.stats.frames,
        whole.stats.frames
    );
    assert_eq!(planned.stats.bracket_retakes, 0);
    assert!(short.stats.bracket_retakes > 10);
}

/// Combining each level with the one before it (a block's measurement is one
/// more of its children's light) takes noise out of T: against the scene's
/// ground truth, the dual image's error falls on the plane (shot noise is most
/// of it there), for the adaptive scheme and the paper's hierarchical rule,
/// and the energy stays where it was.
#[test]
fn combining_levels_lowers_the_error_against_the_ground_truth() {
    let s = scene(SceneKind::Plane, (128, 96), (80, 60), 1, 3);
    for scheme in [Scheme::from_name("adaptive").unwrap(), paper_hierarchical()] {
        let run = |combine: bool, seed: u64| {
            let mut cams = vec![SimCamera::new(s.clone(), 0, SensorModel::default(), seed)];
            let mut settings = CaptureSettings::new(scheme.clone(), bracket());
            settings.combine_levels = combine;
            let c = capture_in_process(&mut cams, &settings, &mut |_| {});
            evaluate(&s, &c.transport, Reconstruction::Bicubic, 2, 1)
        };
        for seed in [1, 2] {
            let (apart, combined) = (run(false, seed), run(true, seed));
            println!(
                "{scheme:?} seed {seed}: dual {:.5} -> {:.5}, energy {:.4} -> {:.4}",
                apart.dual_rel_rmse,
                combined.dual_rel_rmse,
                apart.energy_ratio,
                combined.energy_ratio
            );
            assert!(
                combined.dual_rel_rmse < 0.95 * apart.dual_rel_rmse,
                "{scheme:?} seed {seed}: {} against {}",
                combined.dual_rel_rmse,
                apart.dual_rel_rmse
            );
            assert!((combined.energy_ratio - apart.energy_ratio).abs() < 0.01);
        }
    }
}
