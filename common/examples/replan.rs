//! Plans a stored capture's levels again from their stored summaries and
//! times the adaptive planner on each (the planning a capture does between
//! two levels, alone on the machine):
//!
//! ```text
//! cargo run --release -p common --example replan -- STORE [TABU_WORK]
//! ```
//!
//! `TABU_WORK`: the tabu search's work per level after DSATUR (0, the
//! default: DSATUR alone; a capture gives it its bracket's exposure time
//! in microseconds times `colouring::TABU_WORK_PER_US`). `RUST_LOG=debug`
//! shows each search's bounds and work.
use common::acquisition::AdaptivePlanner;
use common::colouring::Colouring;
use common::geometry::{BlockGrid, ProjectorSize};
use common::store::Store;
use std::time::Instant;

fn main() -> Result<(), String> {
    common::logging::init(false);
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .ok_or("usage: replan STORE [TABU_WORK]".to_string())?;
    let search: u64 = match args.next() {
        Some(s) => s.parse().map_err(|e| format!("tabu work '{s}': {e}"))?,
        None => 0,
    };
    let store = Store::open(std::path::Path::new(&dir)).map_err(|e| e.to_string())?;
    let m = &store.manifest;
    let p = ProjectorSize {
        width: m.projector.width,
        height: m.projector.height,
    };
    // (The capture's last level stores no checkpoint: nothing is planned
    // from it.)
    let levels: Vec<Option<u32>> = m
        .progress
        .iter()
        .filter(|l| !l.last)
        .map(|l| l.level)
        .collect();
    for level in levels {
        let summaries = (0..m.cameras.len())
            .map(|c| store.read_checkpoint(c, level).map(|s| s.0))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| e.to_string())?;
        let Some(BlockGrid::Quad { level: parent }) = summaries.iter().find_map(|s| s.grid) else {
            continue;
        };
        if summaries.iter().all(|s| s.subdivided.is_empty()) {
            continue;
        }
        let (mut ms, mut frames) = (Vec::new(), 0);
        for _ in 0..15 {
            let mut planner = AdaptivePlanner::new(p, Colouring::Dsatur).with_search_budget(search);
            let t = Instant::now();
            frames = planner.plan_children(parent, &summaries).len();
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        let name = level.map_or("calibration".to_string(), |l| format!("level {l}"));
        println!(
            "after {name}: {frames} frames for quad level {}, planned in {:.2} ms (median of 15; fastest {:.2})",
            parent + 1,
            ms[7],
            ms[0]
        );
    }
    Ok(())
}
