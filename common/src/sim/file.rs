//! Scenes loaded from transport files: dense float32 `.npy` of shape
//! `(camera_h * camera_w, projector_h * projector_w, 3)`, one file per camera,
//! pixels in row-major order (row 0 at the top, then x). Format documented in
//! `docs/transport-files.md`. Files are streamed row by row into sparse rows, so
//! a file larger than memory as a dense array still loads if its non-zeros fit.

use super::scene::{CameraTruth, Region, RgbRows, SceneParams, SimScene};
use crate::io::stream_dense_transport;

pub fn load(params: SceneParams) -> Result<SimScene, String> {
    if params.transport_files.len() != params.cameras.len() {
        return Err(format!(
            "scene kind 'file' needs one transport file per camera: {} cameras, {} files",
            params.cameras.len(),
            params.transport_files.len()
        ));
    }
    let p = params.projector;
    let mut cameras = Vec::new();
    for (spec, path) in params.cameras.iter().zip(&params.transport_files) {
        let n = spec.width as usize * spec.height as usize;
        let mut rows = RgbRows {
            offsets: Vec::with_capacity(n + 1),
            ..Default::default()
        };
        rows.offsets.push(0);
        stream_dense_transport(path, n, p.pixels(), 0.0, &mut |_, entries| {
            for &(j, v) in entries {
                rows.cols.push(j);
                rows.vals.push(v);
            }
            rows.offsets.push(rows.cols.len() as u64);
        })
        .map_err(|e| e.to_string())?;
        let regions = (0..n)
            .map(|k| {
                if rows.offsets[k] == rows.offsets[k + 1] {
                    Region::Background
                } else {
                    Region::Floor
                }
            })
            .collect();
        cameras.push(CameraTruth {
            width: spec.width,
            height: spec.height,
            rows: Vec::new(),
            rgb_rows: Some(rows),
            low_rank: None,
            regions,
            by_column: Default::default(),
        });
    }
    Ok(SimScene { params, cameras })
}
