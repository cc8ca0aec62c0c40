//! Tests of the planners and trackers against hand-computed examples.

use super::*;
use crate::geometry::quad;

fn summary(level: u8, subdivided: Vec<u32>, conflict_sets: Vec<Vec<u32>>) -> LevelSummary {
    LevelSummary {
        grid: Some(BlockGrid::Quad { level }),
        subdivided,
        conflict_sets,
        ..Default::default()
    }
}

fn frames_of(plan: &LevelPlan) -> Vec<Vec<u32>> {
    plan.frames
        .iter()
        .map(|f| match f {
            Pattern::Blocks { ids, .. } => ids.clone(),
            other => panic!("{other:?}"),
        })
        .collect()
}

/// The paper's Figure 5: an 8 x 8 projector. Level 2's blocks 2 and 4 (top-left
/// and bottom-right, lit in frames 2 and 4) conflict; level 3 finds two more
/// conflicts and culls one block. 21 frames; 13 without conflicts.
#[test]
fn figure_5_takes_21_frames_and_13_without_conflicts() {
    let p = ProjectorSize::new(8, 8);
    for (conflicts, expected) in [(true, 21), (false, 13)] {
        let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur);
        let mut frames = 1; // the floodlit frame
        let l1 = planner.next_level(&[summary(0, vec![0], vec![])]).unwrap();
        assert_eq!(l1.frames.len(), 4);
        frames += l1.frames.len();
        // Quad level 1 ids: 0 TL, 1 TR, 2 BL, 3 BR.
        let sets = if conflicts { vec![vec![0, 3]] } else { vec![] };
        let l2 = planner
            .next_level(&[summary(1, vec![0, 1, 2, 3], sets)])
            .unwrap();
        assert_eq!(l2.frames.len(), if conflicts { 8 } else { 4 });
        frames += l2.frames.len();
        // Level 3: one block measured nothing (culled); two new conflicts between
        // blocks of different parents.
        let mut keep: Vec<u32> = (0..16).collect();
        keep.retain(|&b| b != 9);
        let sets = if conflicts {
            vec![vec![5, 10], vec![6, 12]]
        } else {
            vec![]
        };
        let l3 = planner
            .next_level(&[summary(2, keep, sets.clone())])
            .unwrap();
        assert_eq!(l3.frames.len(), if conflicts { 8 } else { 4 });
        assert!(l3.last);
        // The culled block's children are never lit; conflicting children never share a frame.
        let f3 = frames_of(&l3);
        let mut kids = Vec::new();
        quad::children(2, 9, p, &mut kids);
        assert!(f3.iter().all(|f| kids.iter().all(|k| !f.contains(k))));
        for set in &sets {
            let mut group = Vec::new();
            for &b in set {
                quad::children(2, b, p, &mut group);
            }
            for f in &f3 {
                assert!(group.iter().filter(|g| f.contains(g)).count() <= 1);
            }
        }
        frames += l3.frames.len();
        assert!(planner.next_level(&[summary(3, vec![], vec![])]).is_none());
        assert_eq!(frames, expected);
        // Without conflicts: 4 log4(pq) + 1.
        if !conflicts {
            assert_eq!(frames as f64, 4.0 * (64f64).log(4.0) + 1.0);
        }
    }
}

/// Drives a planner and trackers against an exact, noise-free transport given as
/// rows of (projector pixel, value), and returns each camera's recovered entries
/// summed per projector pixel (box reconstruction of every level).
fn run_exact(
    p: ProjectorSize,
    scheme: &Scheme,
    cams: &[Vec<Vec<(u32, f32)>>],
    floor: f32,
) -> Vec<Vec<Vec<f32>>> {
    let render = |rows: &Vec<Vec<(u32, f32)>>, raster: &[u8]| -> Vec<Rgb> {
        rows.iter()
            .map(|r| {
                let v: f32 = r.iter().map(|&(j, t)| t * raster[j as usize] as f32).sum();
                [v; 3]
            })
            .collect()
    };
    let mut planner = scheme.planner(p);
    let mut trackers: Vec<_> = cams
        .iter()
        .map(|c| scheme.tracker(p, c.len(), floor))
        .collect();
    let mut out: Vec<Vec<Vec<f32>>> = cams
        .iter()
        .map(|c| vec![vec![0.0; p.pixels()]; c.len()])
        .collect();
    let mut deposit = |cam: usize, e: Option<LevelEntries>| {
        if let Some(e) = e {
            for x in e.entries {
                let r = e.grid.rect(x.block, p);
                for y in r.y0..r.y1 {
                    for xx in r.x0..r.x1 {
                        out[cam][x.pixel as usize][(y * p.width + xx) as usize] +=
                            x.rgb[0] / r.area() as f32;
                    }
                }
            }
        }
    };
    let mut raster = vec![1u8; p.pixels()];
    let mut summaries = Vec::new();
    for (i, t) in trackers.iter_mut().enumerate() {
        let o = t.calibrate(&render(&cams[i], &raster));
        deposit(i, o.entries);
        summaries.push(o.summary);
    }
    while let Some(plan) = planner.next_level(&summaries) {
        for t in trackers.iter_mut() {
            t.begin_level(&plan);
        }
        for (f, pat) in plan.frames.iter().enumerate() {
            pat.rasterize(p, &mut raster);
            for (i, t) in trackers.iter_mut().enumerate() {
                t.observe(f, render(&cams[i], &raster));
            }
        }
        summaries.clear();
        for (i, t) in trackers.iter_mut().enumerate() {
            let o = t.end_level();
            deposit(i, o.entries);
            summaries.push(o.summary);
        }
    }
    out
}

/// A hand-made transport: pixel 0 sees two far-apart projector pixels (a mirror
/// path), pixel 1 a 2 x 1 spot, pixel 2 nothing, pixel 3 one pixel on another
/// camera's conflict. Every scheme recovers it exactly.
#[test]
fn adaptive_and_hierarchical_recover_a_hand_made_transport_exactly() {
    let p = ProjectorSize::new(6, 5); // not a power of two
    let w = p.width;
    let cam_a = vec![
        vec![(0, 0.5), (4 * w + 5, 0.25)],
        vec![(2 * w + 2, 0.3), (2 * w + 3, 0.2)],
        vec![],
        vec![(w + 4, 0.7)],
    ];
    let cam_b = vec![vec![(0, 0.1), (w + 4, 0.4)]];
    for scheme in [
        Scheme::Adaptive {
            colouring: Colouring::Dsatur,
        },
        Scheme::Adaptive {
            colouring: Colouring::Greedy,
        },
        Scheme::Hierarchical {
            colouring: Colouring::Dsatur,
            subdivide_above: 2.0,
            min_share: 0.0,
            concentration: 0.0,
        },
        Scheme::BruteForce { square: 1 },
    ] {
        let got = run_exact(p, &scheme, &[cam_a.clone(), cam_b.clone()], 1e-3);
        for (cam, truth) in [&cam_a, &cam_b].iter().enumerate() {
            for (k, row) in truth.iter().enumerate() {
                let mut dense = vec![0.0f32; p.pixels()];
                for &(j, t) in row {
                    dense[j as usize] += t;
                }
                for j in 0..p.pixels() {
                    assert!(
                        (got[cam][k][j] - dense[j]).abs() < 1e-6,
                        "{scheme:?} camera {cam} pixel {k} projector pixel {j}: {} vs {}",
                        got[cam][k][j],
                        dense[j]
                    );
                }
            }
        }
    }
}

/// Hierarchical assembly stores faint, spread-out light at a coarse level
/// instead of losing it; the plain adaptive scheme loses it below the noise floor.
#[test]
fn hierarchical_keeps_faint_diffuse_energy_that_adaptive_loses() {
    let p = ProjectorSize::new(8, 8);
    // One pixel: a bright direct spot plus a faint uniform glow from everywhere.
    let glow = 0.004f32; // per projector pixel: 0.256 in total
    let mut row: Vec<(u32, f32)> = (0..64).map(|j| (j, glow)).collect();
    row[27].1 += 1.0;
    let floor = 0.01; // each pixel's glow is below the floor; a quadrant's is not
    let total: f32 = row.iter().map(|x| x.1).sum();
    let energy = |scheme: Scheme| -> f32 {
        run_exact(p, &scheme, &[vec![row.clone()]], floor)[0][0]
            .iter()
            .sum()
    };
    let hier = energy(Scheme::Hierarchical {
        colouring: Colouring::Dsatur,
        subdivide_above: 8.0,
        min_share: 0.0,
        concentration: 0.0,
    });
    let adap = energy(Scheme::Adaptive {
        colouring: Colouring::Dsatur,
    });
    // All of it but the spot's three pixel-level siblings, each below the floor.
    assert!(
        (hier - (total - 3.0 * glow)).abs() < 1e-4,
        "hierarchical kept {hier} of {total}"
    );
    assert!(adap < total - 0.2, "adaptive kept {adap} of {total}");
}

/// Fixed block scan on exact direct transport (one projector pixel per camera pixel).
#[test]
fn fixed_blocks_recover_local_transport() {
    let p = ProjectorSize::new(20, 12);
    let rows: Vec<Vec<(u32, f32)>> = (0..p.pixels() as u32)
        .step_by(7)
        .map(|j| vec![(j, 0.5 + (j % 5) as f32 * 0.1)])
        .collect();
    let got = run_exact(
        p,
        &Scheme::FixedBlocks { block: 4 },
        std::slice::from_ref(&rows),
        1e-3,
    );
    for (k, row) in rows.iter().enumerate() {
        let (j, t) = row[0];
        assert!((got[0][k][j as usize] - t).abs() < 1e-6, "pixel {k}");
        assert!((got[0][k].iter().sum::<f32>() - t).abs() < 1e-6);
    }
}

/// A pixel that stored a faint coarse block measures, at finer levels, the
/// light of that block's descendants whenever another pixel has them lit in
/// the same frame; the tracker subtracts it, so the pixel's energy comes out
/// exact: here pixel A stores three quadrants of a uniform glow at level 1
/// and pixel B's spot lies in one of them, lit beside A's candidates in every
/// frame of levels 2 and 3.
#[test]
fn hierarchical_subtracts_the_light_of_stored_blocks_lit_for_other_pixels() {
    let p = ProjectorSize::new(8, 8);
    let glow = 0.004f32;
    let mut a: Vec<(u32, f32)> = (0..64).map(|j| (j, glow)).collect();
    a[27].1 += 1.0; // top-left quadrant
    let b = vec![(62u32, 1.0f32)]; // bottom-right quadrant, stored by A
    let floor = 0.01; // one pixel's glow is below it, a 2 x 2 block's above
    let got = run_exact(
        p,
        &Scheme::Hierarchical {
            colouring: Colouring::Dsatur,
            subdivide_above: 8.0,
            min_share: 0.0,
            concentration: 0.0,
        },
        &[vec![a.clone(), b.clone()]],
        floor,
    );
    let total: f32 = a.iter().map(|x| x.1).sum();
    // All of A but the spot's three pixel-level siblings (each below the floor).
    let energy: f32 = got[0][0].iter().sum();
    assert!(
        (energy - (total - 3.0 * glow)).abs() < 1e-5,
        "pixel A: {energy} of {total}"
    );
    // B exactly: its spot and nothing of A's glow.
    for (j, &v) in got[0][1].iter().enumerate() {
        let want = if j == 62 { 1.0 } else { 0.0 };
        assert!((v - want).abs() < 1e-6, "pixel B, projector pixel {j}: {v}");
    }
}
