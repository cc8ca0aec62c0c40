//! Simulated scenes with exact ground-truth transport `T_true`, one per camera.
//!
//! A scene answers `T_true p` and `T_true^T c` for any pattern at full projector
//! resolution without ever forming a dense matrix: transport is a sum of
//! components that are each cheap to apply (sparse rows for direct light, mirror
//! paths and caustics; a low-rank smooth kernel for diffuse inter-reflection).
//! Every component is exact: the matrix it applies *is* the ground truth.
//!
//! Geometry of the procedural scenes: the projector looks straight down on a
//! textured floor `z = 0`, pixel `(u, v)` landing at world `((u + 0.5) / W,
//! (v + 0.5) / W)`. A floating card casts a shadow straight beneath it. Cameras
//! are pinholes on a ring above the floor, each framing the lit area. Units: an
//! entry `T[k, j]` is the fraction of projector pixel `j`'s power that camera pixel
//! `k` receives, times the reflectances on the way.

use super::rng::Rng;
use crate::acquisition::Rgb;
use crate::geometry::ProjectorSize;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Which built-in scene (or a transport file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SceneKind {
    /// Direct light on a textured floor, an occluder and its shadow.
    Plane,
    /// `plane` plus a mirror (pixels that see far-away projector pixels), a lens
    /// that focuses many projector pixels onto a few camera pixels, and weak
    /// inter-reflection from a wall.
    MirrorCaustic,
    /// A corner: floor and a red wall with strong diffuse inter-reflection.
    DiffuseBox,
    /// Dense float32 `.npy` transport, one file per camera (see docs/transport-files.md).
    File,
}

impl SceneKind {
    pub fn from_name(s: &str) -> Option<SceneKind> {
        Some(match s {
            "plane" => SceneKind::Plane,
            "mirror-caustic" => SceneKind::MirrorCaustic,
            "diffuse-box" => SceneKind::DiffuseBox,
            "file" => SceneKind::File,
            _ => return None,
        })
    }
    pub fn name(&self) -> &'static str {
        match self {
            SceneKind::Plane => "plane",
            SceneKind::MirrorCaustic => "mirror-caustic",
            SceneKind::DiffuseBox => "diffuse-box",
            SceneKind::File => "file",
        }
    }
}

/// Where a simulated camera stands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraPose {
    /// Angle around the vertical axis, 0 = south of the scene looking north.
    pub azimuth_deg: f32,
    /// Angle above the floor.
    pub elevation_deg: f32,
    /// Distance from the scene centre, in floor widths.
    #[serde(default = "default_distance")]
    pub distance: f32,
}

fn default_distance() -> f32 {
    1.6
}

impl CameraPose {
    /// The default ring of `n` cameras: spread over 70 degrees of azimuth, 55-65 up.
    pub fn ring(n: usize, i: usize) -> CameraPose {
        let t = if n <= 1 {
            0.5
        } else {
            i as f32 / (n - 1) as f32
        };
        CameraPose {
            azimuth_deg: -35.0 + 70.0 * t,
            elevation_deg: 60.0 + 5.0 * ((i % 2) as f32 - 0.5),
            distance: default_distance(),
        }
    }
}

/// A simulated camera's resolution and pose.
#[derive(Clone, Debug, PartialEq)]
pub struct SimCameraSpec {
    pub width: u32,
    pub height: u32,
    pub pose: CameraPose,
}

/// Parameters of a procedural scene.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneParams {
    pub kind: SceneKind,
    pub seed: u64,
    pub projector: ProjectorSize,
    pub cameras: Vec<SimCameraSpec>,
    /// Projector point spread (Gaussian sigma) in projector pixels.
    pub psf_sigma_px: f32,
    /// Light a black pattern still emits, as a fraction of white.
    pub projector_dark_level: f32,
    /// Transport files for `SceneKind::File`, one per camera.
    pub transport_files: Vec<PathBuf>,
}

/// Region of a camera pixel, for per-region error reports.
#[repr(u8)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Region {
    Background = 0,
    Floor = 1,
    Card = 2,
    Shadow = 3,
    Mirror = 4,
    Caustic = 5,
}

impl Region {
    pub fn name(&self) -> &'static str {
        match self {
            Region::Background => "background",
            Region::Floor => "floor",
            Region::Card => "card",
            Region::Shadow => "shadow",
            Region::Mirror => "mirror",
            Region::Caustic => "caustic",
        }
    }
}

/// Rows of a sparse matrix with one colour per row: `T[k, j] = colour[k] * w`.
#[derive(Clone, Debug, Default)]
pub struct ColourRows {
    pub offsets: Vec<u32>,
    pub cols: Vec<u32>,
    pub weights: Vec<f32>,
    pub colour: Vec<Rgb>,
}

/// Rows of a sparse matrix with a colour per entry (loaded transport files).
#[derive(Clone, Debug, Default)]
pub struct RgbRows {
    pub offsets: Vec<u64>,
    pub cols: Vec<u32>,
    pub vals: Vec<Rgb>,
}

/// `T[k, j] = a[k] * b[j] * sum_{P,Q} phi_P(k) K[P][Q] psi_Q(j)`, with bilinear hat
/// functions `phi` on a grid over the camera image and `psi` on a grid over the
/// projector: smooth, dense, and applied in O(pixels + grid^2).
#[derive(Clone, Debug)]
pub struct LowRank {
    pub cam_grid: (u32, u32),
    pub proj_grid: (u32, u32),
    pub a: Vec<Rgb>,
    pub b: Vec<Rgb>,
    /// `cam_nodes x proj_nodes`, row-major.
    pub kernel: Vec<Rgb>,
}

/// Ground-truth transport of one camera.
#[derive(Clone, Debug)]
pub struct CameraTruth {
    pub width: u32,
    pub height: u32,
    pub rows: Vec<ColourRows>,
    pub rgb_rows: Option<RgbRows>,
    pub low_rank: Option<LowRank>,
    pub regions: Vec<Region>,
    /// The sparse components by columns, built on the first sparse frame
    /// ([`CameraTruth::render`]).
    pub by_column: std::sync::OnceLock<super::render::Columns>,
}

/// A simulated scene: every camera's exact transport.
#[derive(Clone, Debug)]
pub struct SimScene {
    pub params: SceneParams,
    pub cameras: Vec<CameraTruth>,
}

pub(super) fn add(a: &mut Rgb, b: Rgb, s: f32) {
    a[0] += b[0] * s;
    a[1] += b[1] * s;
    a[2] += b[2] * s;
}

/// Bilinear hat weights of coordinate `x` in `[0, n)` on a grid of `nodes` nodes
/// spanning the axis: `[(node, weight); 2]`.
fn hat(x: f32, n: u32, nodes: u32) -> [(u32, f32); 2] {
    if nodes <= 1 {
        return [(0, 1.0), (0, 0.0)];
    }
    let t = ((x + 0.5) / n as f32 * (nodes - 1) as f32).clamp(0.0, (nodes - 1) as f32);
    let i = (t.floor() as u32).min(nodes - 2);
    let f = t - i as f32;
    [(i, 1.0 - f), (i + 1, f)]
}

impl LowRank {
    pub(super) fn cam_nodes(&self) -> usize {
        (self.cam_grid.0 * self.cam_grid.1) as usize
    }
    pub(super) fn proj_nodes(&self) -> usize {
        (self.proj_grid.0 * self.proj_grid.1) as usize
    }

    pub(super) fn weights(grid: (u32, u32), w: u32, h: u32, k: usize) -> [(usize, f32); 4] {
        let (x, y) = ((k % w as usize) as f32, (k / w as usize) as f32);
        let hx = hat(x, w, grid.0);
        let hy = hat(y, h, grid.1);
        let mut out = [(0usize, 0.0f32); 4];
        for (i, &(ny, wy)) in hy.iter().enumerate() {
            for (j, &(nx, wx)) in hx.iter().enumerate() {
                out[i * 2 + j] = ((ny * grid.0 + nx) as usize, wy * wx);
            }
        }
        out
    }

    /// `T p`, added into `out` (camera pixels).
    fn apply(&self, p: ProjectorSize, cam: (u32, u32), pattern: &[Rgb], out: &mut [Rgb]) {
        let proj = self.project(p, pattern);
        self.expand(&proj, cam, out);
    }

    /// The projector-node coefficients of a pattern: `sum_j psi_Q(j) b[j] p[j]`.
    fn project(&self, p: ProjectorSize, pattern: &[Rgb]) -> Vec<Rgb> {
        let pn = self.proj_nodes();
        let proj: Vec<Rgb> = pattern
            .par_chunks(p.width as usize * 8)
            .enumerate()
            .fold(
                || vec![[0.0f32; 3]; pn],
                |mut acc, (c, chunk)| {
                    let base = c * p.width as usize * 8;
                    for (i, v) in chunk.iter().enumerate() {
                        let j = base + i;
                        let b = self.b[j];
                        let bv = [b[0] * v[0], b[1] * v[1], b[2] * v[2]];
                        for (q, w) in Self::weights(self.proj_grid, p.width, p.height, j) {
                            add(&mut acc[q], bv, w);
                        }
                    }
                    acc
                },
            )
            .reduce(
                || vec![[0.0f32; 3]; pn],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(&b) {
                        add(x, *y, 1.0);
                    }
                    a
                },
            );
        proj
    }

    /// `T p` from the pattern's projector-node coefficients, added into `out`.
    pub(super) fn expand(&self, proj: &[Rgb], cam: (u32, u32), out: &mut [Rgb]) {
        let pn = self.proj_nodes();
        let node: Vec<Rgb> = (0..self.cam_nodes())
            .map(|pi| {
                let mut s = [0.0f32; 3];
                for (q, v) in proj.iter().enumerate() {
                    let k = self.kernel[pi * pn + q];
                    s[0] += k[0] * v[0];
                    s[1] += k[1] * v[1];
                    s[2] += k[2] * v[2];
                }
                s
            })
            .collect();
        out.par_iter_mut().enumerate().for_each(|(k, o)| {
            let mut s = [0.0f32; 3];
            for (n, w) in Self::weights(self.cam_grid, cam.0, cam.1, k) {
                add(&mut s, node[n], w);
            }
            let a = self.a[k];
            o[0] += a[0] * s[0];
            o[1] += a[1] * s[1];
            o[2] += a[2] * s[2];
        });
    }

    /// `T^T c`, added into `out` (projector pixels).
    fn apply_t(&self, p: ProjectorSize, cam: (u32, u32), c: &[Rgb], out: &mut [Rgb]) {
        let cn = self.cam_nodes();
        let pn = self.proj_nodes();
        let mut node = vec![[0.0f32; 3]; cn];
        for (k, v) in c.iter().enumerate() {
            let a = self.a[k];
            let av = [a[0] * v[0], a[1] * v[1], a[2] * v[2]];
            for (n, w) in Self::weights(self.cam_grid, cam.0, cam.1, k) {
                add(&mut node[n], av, w);
            }
        }
        let proj: Vec<Rgb> = (0..pn)
            .map(|q| {
                let mut s = [0.0f32; 3];
                for (pi, v) in node.iter().enumerate() {
                    let k = self.kernel[pi * pn + q];
                    s[0] += k[0] * v[0];
                    s[1] += k[1] * v[1];
                    s[2] += k[2] * v[2];
                }
                s
            })
            .collect();
        out.par_iter_mut().enumerate().for_each(|(j, o)| {
            let mut s = [0.0f32; 3];
            for (q, w) in Self::weights(self.proj_grid, p.width, p.height, j) {
                add(&mut s, proj[q], w);
            }
            let b = self.b[j];
            o[0] += b[0] * s[0];
            o[1] += b[1] * s[1];
            o[2] += b[2] * s[2];
        });
    }

    /// One entry `T[k, j]`.
    pub fn entry(&self, p: ProjectorSize, cam: (u32, u32), k: usize, j: usize) -> Rgb {
        let pn = self.proj_nodes();
        let mut s = [0.0f32; 3];
        for (n, wn) in Self::weights(self.cam_grid, cam.0, cam.1, k) {
            for (q, wq) in Self::weights(self.proj_grid, p.width, p.height, j) {
                add(&mut s, self.kernel[n * pn + q], wn * wq);
            }
        }
        let (a, b) = (self.a[k], self.b[j]);
        [a[0] * b[0] * s[0], a[1] * b[1] * s[1], a[2] * b[2] * s[2]]
    }
}

impl CameraTruth {
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// `T_true p` for an RGB projector pattern (`p.pixels()` values).
    pub fn apply(&self, p: ProjectorSize, pattern: &[Rgb]) -> Vec<Rgb> {
        assert_eq!(pattern.len(), p.pixels());
        let mut out = vec![[0.0f32; 3]; self.pixels()];
        out.par_iter_mut().enumerate().for_each(|(k, o)| {
            for r in &self.rows {
                let (a, b) = (r.offsets[k] as usize, r.offsets[k + 1] as usize);
                if a == b {
                    continue;
                }
                let mut s = [0.0f32; 3];
                for i in a..b {
                    add(&mut s, pattern[r.cols[i] as usize], r.weights[i]);
                }
                let c = r.colour[k];
                o[0] += c[0] * s[0];
                o[1] += c[1] * s[1];
                o[2] += c[2] * s[2];
            }
            if let Some(r) = &self.rgb_rows {
                for i in r.offsets[k] as usize..r.offsets[k + 1] as usize {
                    let (v, q) = (r.vals[i], pattern[r.cols[i] as usize]);
                    o[0] += v[0] * q[0];
                    o[1] += v[1] * q[1];
                    o[2] += v[2] * q[2];
                }
            }
        });
        if let Some(lr) = &self.low_rank {
            lr.apply(p, (self.width, self.height), pattern, &mut out);
        }
        out
    }

    /// `T_true^T c` for an RGB camera image: the dual image under light `c`.
    pub fn apply_transpose(&self, p: ProjectorSize, c: &[Rgb]) -> Vec<Rgb> {
        assert_eq!(c.len(), self.pixels());
        let n = p.pixels();
        let chunk = (self.pixels() / (rayon::current_num_threads() * 4)).max(1024);
        let mut out = (0..self.pixels())
            .into_par_iter()
            .step_by(chunk)
            .fold(
                || vec![[0.0f32; 3]; n],
                |mut acc, start| {
                    for k in start..(start + chunk).min(self.pixels()) {
                        let v = c[k];
                        for r in &self.rows {
                            let col = r.colour[k];
                            let cv = [col[0] * v[0], col[1] * v[1], col[2] * v[2]];
                            for i in r.offsets[k] as usize..r.offsets[k + 1] as usize {
                                add(&mut acc[r.cols[i] as usize], cv, r.weights[i]);
                            }
                        }
                        if let Some(r) = &self.rgb_rows {
                            for i in r.offsets[k] as usize..r.offsets[k + 1] as usize {
                                let t = r.vals[i];
                                let o = &mut acc[r.cols[i] as usize];
                                o[0] += t[0] * v[0];
                                o[1] += t[1] * v[1];
                                o[2] += t[2] * v[2];
                            }
                        }
                    }
                    acc
                },
            )
            .reduce(
                || vec![[0.0f32; 3]; n],
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(&b) {
                        add(x, *y, 1.0);
                    }
                    a
                },
            );
        if let Some(lr) = &self.low_rank {
            lr.apply_t(p, (self.width, self.height), c, &mut out);
        }
        out
    }

    /// The full row `T_true[k, :]` as (projector pixel, value), summed over components.
    pub fn row(&self, p: ProjectorSize, k: usize) -> Vec<(u32, Rgb)> {
        let mut m: std::collections::BTreeMap<u32, Rgb> = Default::default();
        for r in &self.rows {
            for i in r.offsets[k] as usize..r.offsets[k + 1] as usize {
                add(m.entry(r.cols[i]).or_default(), r.colour[k], r.weights[i]);
            }
        }
        if let Some(r) = &self.rgb_rows {
            for i in r.offsets[k] as usize..r.offsets[k + 1] as usize {
                add(m.entry(r.cols[i]).or_default(), r.vals[i], 1.0);
            }
        }
        if let Some(lr) = &self.low_rank {
            for j in 0..p.pixels() {
                add(
                    m.entry(j as u32).or_default(),
                    lr.entry(p, (self.width, self.height), k, j),
                    1.0,
                );
            }
        }
        m.into_iter().collect()
    }
}

// ---------------------------------------------------------------------------
// Procedural geometry.

type V3 = [f32; 3];

fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn dot(a: V3, b: V3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: V3) -> V3 {
    let l = dot(a, a).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

/// A pinhole camera framing the floor.
#[derive(Clone, Copy, Debug)]
struct Pinhole {
    centre: V3,
    fwd: V3,
    right: V3,
    up: V3,
    focal_px: f32,
    w: u32,
    h: u32,
}

impl Pinhole {
    fn new(pose: &CameraPose, w: u32, h: u32, floor: (f32, f32)) -> Pinhole {
        let target = [floor.0 / 2.0, floor.1 / 2.0, 0.0];
        let (az, el) = (
            pose.azimuth_deg.to_radians(),
            pose.elevation_deg.to_radians(),
        );
        let d = pose.distance;
        let centre = [
            target[0] + d * el.cos() * az.sin(),
            target[1] + d * el.cos() * az.cos(),
            d * el.sin(),
        ];
        let fwd = norm(sub(target, centre));
        let right = norm(cross(fwd, [0.0, 0.0, 1.0]));
        let up = cross(right, fwd);
        let mut cam = Pinhole {
            centre,
            fwd,
            right,
            up,
            focal_px: 1.0,
            w,
            h,
        };
        // Frame the floor's corners (and the card above it) in 92% of the image.
        let mut ext_x: f32 = 1e-6;
        let mut ext_y: f32 = 1e-6;
        for &(x, y, z) in &[
            (0.0, 0.0, 0.0),
            (floor.0, 0.0, 0.0),
            (0.0, floor.1, 0.0),
            (floor.0, floor.1, 0.0),
        ] {
            let v = sub([x, y, z], centre);
            let zc = dot(v, fwd);
            ext_x = ext_x.max((dot(v, right) / zc).abs());
            ext_y = ext_y.max((dot(v, up) / zc).abs());
        }
        cam.focal_px = 0.92 * (w as f32 / 2.0 / ext_x).min(h as f32 / 2.0 / ext_y);
        cam
    }

    fn ray(&self, px: f32, py: f32) -> V3 {
        let u = (px - self.w as f32 / 2.0) / self.focal_px;
        let v = (py - self.h as f32 / 2.0) / self.focal_px;
        norm([
            self.fwd[0] + u * self.right[0] - v * self.up[0],
            self.fwd[1] + u * self.right[1] - v * self.up[1],
            self.fwd[2] + u * self.right[2] - v * self.up[2],
        ])
    }

    /// Where the ray through image point (px, py) meets the plane z = `height`.
    fn hit(&self, px: f32, py: f32, height: f32) -> Option<V3> {
        let d = self.ray(px, py);
        if d[2].abs() < 1e-9 {
            return None;
        }
        let t = (height - self.centre[2]) / d[2];
        (t > 0.0).then(|| [self.centre[0] + t * d[0], self.centre[1] + t * d[1], height])
    }

    /// Image coordinates (pixel units, pixel centres at +0.5) of a world point.
    fn project(&self, w: V3) -> Option<(f32, f32)> {
        let v = sub(w, self.centre);
        let z = dot(v, self.fwd);
        (z > 1e-6).then(|| {
            (
                dot(v, self.right) / z * self.focal_px + self.w as f32 / 2.0,
                -dot(v, self.up) / z * self.focal_px + self.h as f32 / 2.0,
            )
        })
    }
}

#[derive(Clone, Copy, Debug)]
struct WRect {
    x0: f32,
    y0: f32,
    x1: f32,
    y1: f32,
}

impl WRect {
    fn contains(&self, x: f32, y: f32) -> bool {
        x >= self.x0 && x < self.x1 && y >= self.y0 && y < self.y1
    }
    fn centre(&self) -> (f32, f32) {
        ((self.x0 + self.x1) / 2.0, (self.y0 + self.y1) / 2.0)
    }
}

/// The layout of a procedural scene, in world units (the floor is 1 wide).
struct Layout {
    floor: (f32, f32),
    card: WRect,
    card_height: f32,
    mirror: Option<(WRect, (f32, f32))>,
    lens: Option<(WRect, (f32, f32), f32)>,
    /// Colour of the wall standing along y = 0, if the scene has one.
    wall: Option<Rgb>,
    indirect_strength: f32,
    palette: [Rgb; 4],
    phase: [f32; 4],
}

impl Layout {
    fn new(kind: &SceneKind, seed: u64, p: ProjectorSize) -> Layout {
        let mut rng = Rng::derive(seed, 1, 0);
        let fh = p.height as f32 / p.width as f32;
        let jitter = |rng: &mut Rng, s: f32| (rng.uniform() - 0.5) * s;
        let cx = 0.62 + jitter(&mut rng, 0.06);
        let cy = fh * (0.55 + jitter(&mut rng, 0.08));
        let card = WRect {
            x0: cx - 0.09,
            y0: cy - 0.07 * fh,
            x1: cx + 0.09,
            y1: cy + 0.07 * fh,
        };
        let mut palette = [[0.0; 3]; 4];
        for c in palette.iter_mut() {
            for ch in c.iter_mut() {
                *ch = 0.25 + 0.6 * rng.uniform();
            }
        }
        let phase = [0.0; 4].map(|_| rng.uniform() * std::f32::consts::TAU);
        let (mirror, lens, wall, strength) = match kind {
            SceneKind::MirrorCaustic => (
                // Pixels on the mirror see the far corner of the floor.
                Some((
                    WRect {
                        x0: 0.06,
                        y0: fh * 0.62,
                        x1: 0.26,
                        y1: fh * 0.9,
                    },
                    (0.78 - 0.06, fh * (0.08 - 0.62)),
                )),
                // Light through the lens focuses into a small spot beside it, 1/6 the size, inverted.
                Some((
                    WRect {
                        x0: 0.32,
                        y0: fh * 0.12,
                        x1: 0.4,
                        y1: fh * 0.12 + 0.08,
                    },
                    (0.22, fh * 0.42),
                    -1.0 / 4.0,
                )),
                Some([0.8, 0.75, 0.7]),
                0.08,
            ),
            SceneKind::DiffuseBox => (None, None, Some([0.85, 0.2, 0.15]), 0.45),
            _ => (None, None, None, 0.0),
        };
        Layout {
            floor: (1.0, fh),
            card,
            card_height: 0.12,
            mirror,
            lens,
            wall,
            indirect_strength: strength,
            palette,
            phase,
        }
    }

    fn floor_albedo(&self, x: f32, y: f32) -> Rgb {
        let checker = (((x * 10.0).floor() as i32 + (y * 10.0).floor() as i32) & 1) as usize;
        let swirl = 0.5 + 0.5 * ((x * 7.0 + self.phase[0]).sin() * (y * 5.0 + self.phase[1]).cos());
        let base = self.palette[checker];
        let alt = self.palette[2 + checker];
        let mut c = [0.0; 3];
        for i in 0..3 {
            c[i] = base[i] * (1.0 - swirl) + alt[i] * swirl;
            c[i] *=
                0.85 + 0.15 * ((x * 40.0 + self.phase[2]).sin() * (y * 37.0 + self.phase[3]).sin());
        }
        c
    }

    const CARD_ALBEDO: Rgb = [0.9, 0.88, 0.82];
    const MIRROR_REFLECTANCE: f32 = 0.85;
    const MIRROR_DIFFUSE: f32 = 0.04;
    const LENS_TINT: Rgb = [0.9, 0.85, 0.7];

    /// True if the projector's light at floor point (x, y) is blocked by the card or diverted by the lens.
    fn floor_unlit(&self, x: f32, y: f32) -> bool {
        self.card.contains(x, y) || self.lens.is_some_and(|(r, _, _)| r.contains(x, y))
    }
}

/// Gaussian point spread of a projector spot centred at continuous pixel
/// coordinates (cx, cy); calls `f(j, weight)` for each projector pixel.
fn splat_psf(p: ProjectorSize, cx: f32, cy: f32, sigma: f32, f: &mut impl FnMut(u32, f32)) {
    let r = (2.5 * sigma).ceil().max(1.0) as i32;
    let (ix, iy) = (cx.round() as i32, cy.round() as i32);
    let mut total = 0.0;
    let mut buf = [(0u32, 0f32); 81];
    let mut n = 0;
    for dy in -r..=r {
        for dx in -r..=r {
            let (x, y) = (ix + dx, iy + dy);
            let g = (-((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)) / (2.0 * sigma * sigma))
                .exp();
            total += g;
            if x >= 0 && y >= 0 && (x as u32) < p.width && (y as u32) < p.height && n < buf.len() {
                buf[n] = (y as u32 * p.width + x as u32, g);
                n += 1;
            }
        }
    }
    for &(j, g) in &buf[..n] {
        if g / total > 1e-4 {
            f(j, g / total);
        }
    }
}

impl SceneParams {
    /// The same scene seen by only the cameras `keep` (rig indices, in that
    /// order): what a node agent simulates. Each camera's transport does not
    /// depend on the other cameras.
    pub fn subset(&self, keep: &[usize]) -> SceneParams {
        let mut p = self.clone();
        p.cameras = keep.iter().map(|&i| self.cameras[i].clone()).collect();
        if !self.transport_files.is_empty() {
            p.transport_files = keep
                .iter()
                .map(|&i| self.transport_files[i].clone())
                .collect();
        }
        p
    }
}

impl SimScene {
    /// Builds a procedural scene (or loads transport files for `SceneKind::File`).
    pub fn build(params: SceneParams) -> Result<SimScene, String> {
        if params.kind == SceneKind::File {
            return super::file::load(params);
        }
        let layout = Layout::new(&params.kind, params.seed, params.projector);
        let cameras = params
            .cameras
            .iter()
            .map(|spec| build_camera(&params, &layout, spec))
            .collect();
        Ok(SimScene { params, cameras })
    }

    pub fn projector(&self) -> ProjectorSize {
        self.params.projector
    }

    /// The light the projector emits for a binary raster (1 = lit), its dark
    /// level included.
    pub fn light(&self, raster: &[u8]) -> super::render::Light {
        super::render::Light::of_raster(raster, self.params.projector_dark_level)
    }

    /// The dual image under `c'' = 1` on every camera: `sum_c T_c^T 1`.
    pub fn dual_of_ones(&self) -> Vec<Rgb> {
        let mut out = vec![[0.0f32; 3]; self.projector().pixels()];
        for cam in &self.cameras {
            let d = cam.apply_transpose(self.projector(), &vec![[1.0; 3]; cam.pixels()]);
            for (o, v) in out.iter_mut().zip(&d) {
                add(o, *v, 1.0);
            }
        }
        out
    }
}

fn build_camera(params: &SceneParams, layout: &Layout, spec: &SimCameraSpec) -> CameraTruth {
    let p = params.projector;
    let (w, h) = (spec.width, spec.height);
    let cam = Pinhole::new(&spec.pose, w, h, layout.floor);
    let pw = p.width as f32;
    let proj_px_area = 1.0 / (pw * pw);
    let sigma = params.psf_sigma_px;
    let to_proj = |x: f32, y: f32| (x * pw - 0.5, y * pw - 0.5);
    let in_floor =
        |x: f32, y: f32| x >= 0.0 && y >= 0.0 && x < layout.floor.0 && y < layout.floor.1;

    // What the ray through image point (x, y) sees, and the area ratio (world
    // area over projector pixel area) of a d x d image patch there.
    struct Seen {
        region: Region,
        point: V3,
        ratio: f32,
    }
    let see = |x: f32, y: f32, d: f32| -> Seen {
        let footprint = |z: f32| -> f32 {
            match (cam.hit(x, y, z), cam.hit(x + d, y, z), cam.hit(x, y + d, z)) {
                (Some(a), Some(b), Some(c)) => {
                    let cr = cross(sub(b, a), sub(c, a));
                    dot(cr, cr).sqrt() / proj_px_area
                }
                _ => 0.0,
            }
        };
        if let Some(q) = cam.hit(x, y, layout.card_height) {
            if layout.card.contains(q[0], q[1]) {
                return Seen {
                    region: Region::Card,
                    point: q,
                    ratio: footprint(layout.card_height),
                };
            }
        }
        match cam.hit(x, y, 0.0) {
            Some(q) if in_floor(q[0], q[1]) => {
                let region = if layout.mirror.is_some_and(|(r, _)| r.contains(q[0], q[1])) {
                    Region::Mirror
                } else if layout.floor_unlit(q[0], q[1]) {
                    Region::Shadow
                } else {
                    Region::Floor
                };
                Seen {
                    region,
                    point: q,
                    ratio: footprint(0.0),
                }
            }
            _ => Seen {
                region: Region::Background,
                point: [0.0; 3],
                ratio: 0.0,
            },
        }
    };
    let centre = |k: usize| ((k % w as usize) as f32 + 0.5, (k / w as usize) as f32 + 0.5);
    let seen: Vec<Seen> = (0..(w * h) as usize)
        .into_par_iter()
        .map(|k| {
            let (x, y) = centre(k);
            see(x, y, 1.0)
        })
        .collect();

    // Direct light and mirror paths. A camera pixel integrates over its whole
    // footprint: where it covers more than one projector pixel (a coarse camera,
    // down to the 1 x 1 photo-resistor) it is supersampled n x n.
    let direct: Vec<Vec<(u32, Rgb)>> = (0..(w * h) as usize)
        .into_par_iter()
        .map(|k| {
            let (cx, cy) = centre(k);
            // Projector pixels the footprint covers on the floor (background included).
            let wide = match (
                cam.hit(cx, cy, 0.0),
                cam.hit(cx + 1.0, cy, 0.0),
                cam.hit(cx, cy + 1.0, 0.0),
            ) {
                (Some(a), Some(b), Some(c)) => {
                    let cr = cross(sub(b, a), sub(c, a));
                    dot(cr, cr).sqrt() / proj_px_area
                }
                _ => 1.0,
            };
            let n = (wide.sqrt().ceil() as u32).clamp(1, 64);
            let d = 1.0 / n as f32;
            let mut row: Vec<(u32, Rgb)> = Vec::new();
            for sy in 0..n {
                for sx in 0..n {
                    let (x, y) = (
                        cx - 0.5 + (sx as f32 + 0.5) * d,
                        cy - 0.5 + (sy as f32 + 0.5) * d,
                    );
                    let s = see(x, y, d);
                    let (albedo, lit) = match s.region {
                        Region::Card => (Layout::CARD_ALBEDO, true),
                        Region::Floor => (layout.floor_albedo(s.point[0], s.point[1]), true),
                        Region::Mirror => {
                            let a = layout.floor_albedo(s.point[0], s.point[1]);
                            (
                                a.map(|v| v * Layout::MIRROR_DIFFUSE),
                                !layout.floor_unlit(s.point[0], s.point[1]),
                            )
                        }
                        _ => ([0.0; 3], false),
                    };
                    if lit {
                        let (u, v) = to_proj(s.point[0], s.point[1]);
                        splat_psf(p, u, v, sigma, &mut |j, g| {
                            row.push((j, albedo.map(|a| a * g * s.ratio)))
                        });
                    }
                    if let (Region::Mirror, Some((mrect, shift))) = (s.region, layout.mirror) {
                        let (mx, my) = (s.point[0] + shift.0, s.point[1] + shift.1);
                        if mrect.contains(s.point[0], s.point[1])
                            && in_floor(mx, my)
                            && !layout.floor_unlit(mx, my)
                        {
                            let colour = layout
                                .floor_albedo(mx, my)
                                .map(|v| v * Layout::MIRROR_REFLECTANCE);
                            let (u, v) = to_proj(mx, my);
                            splat_psf(p, u, v, sigma, &mut |j, g| {
                                row.push((j, colour.map(|a| a * g * s.ratio)))
                            });
                        }
                    }
                }
            }
            row.sort_unstable_by_key(|e| e.0);
            let mut merged: Vec<(u32, Rgb)> = Vec::with_capacity(row.len());
            for (j, v) in row {
                match merged.last_mut() {
                    Some(last) if last.0 == j => (0..3).for_each(|c| last.1[c] += v[c]),
                    _ => merged.push((j, v)),
                }
            }
            merged
        })
        .collect();
    let mut rgb = RgbRows {
        offsets: Vec::with_capacity(direct.len() + 1),
        ..Default::default()
    };
    rgb.offsets.push(0);
    for row in direct {
        for (j, v) in row {
            rgb.cols.push(j);
            rgb.vals.push(v);
        }
        rgb.offsets.push(rgb.cols.len() as u64);
    }
    let mut rows = Vec::new();

    let mut regions: Vec<Region> = seen.iter().map(|s| s.region).collect();

    // Caustic: every projector pixel through the lens lands in a small spot.
    if let Some((lrect, spot, mag)) = layout.lens {
        let (lcx, lcy) = lrect.centre();
        let mut triplets: Vec<(u32, u32, f32)> = Vec::new();
        let (jx0, jx1) = (
            (lrect.x0 * pw).ceil() as u32,
            ((lrect.x1 * pw).ceil() as u32).min(p.width),
        );
        let (jy0, jy1) = (
            (lrect.y0 * pw).ceil() as u32,
            ((lrect.y1 * pw).ceil() as u32).min(p.height),
        );
        for jy in jy0..jy1 {
            for jx in jx0..jx1 {
                let (wx, wy) = ((jx as f32 + 0.5) / pw, (jy as f32 + 0.5) / pw);
                if !lrect.contains(wx, wy) {
                    continue;
                }
                let (sx, sy) = (spot.0 + mag * (wx - lcx), spot.1 + mag * (wy - lcy));
                let Some((px, py)) = cam.project([sx, sy, 0.0]) else {
                    continue;
                };
                let (fx, fy) = (px - 0.5, py - 0.5);
                let (x0, y0) = (fx.floor(), fy.floor());
                for (dx, dy) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0)] {
                    let (cx, cy) = (x0 + dx, y0 + dy);
                    if cx < 0.0 || cy < 0.0 || cx >= w as f32 || cy >= h as f32 {
                        continue;
                    }
                    let wgt = (1.0 - (fx - cx).abs()) * (1.0 - (fy - cy).abs());
                    let k = cy as usize * w as usize + cx as usize;
                    let s = &seen[k];
                    // Visible only where the camera sees that part of the floor.
                    let close = (s.point[0] - sx).abs() < 0.05 && (s.point[1] - sy).abs() < 0.05;
                    if wgt > 1e-4 && close && matches!(s.region, Region::Floor | Region::Caustic) {
                        triplets.push((k as u32, jy * p.width + jx, wgt));
                    }
                }
            }
        }
        triplets.sort_unstable_by_key(|t| (t.0, t.1));
        let n = (w * h) as usize;
        let mut caustic = ColourRows {
            offsets: Vec::with_capacity(n + 1),
            ..Default::default()
        };
        caustic.offsets.push(0);
        let mut t = 0;
        for k in 0..n {
            while t < triplets.len() && triplets[t].0 as usize == k {
                caustic.cols.push(triplets[t].1);
                caustic.weights.push(triplets[t].2);
                t += 1;
            }
            let has = caustic.offsets.last().copied().unwrap() as usize != caustic.cols.len();
            caustic.colour.push(if has {
                regions[k] = Region::Caustic;
                let a = layout.floor_albedo(seen[k].point[0], seen[k].point[1]);
                [0, 1, 2].map(|i| a[i] * Layout::LENS_TINT[i])
            } else {
                [0.0; 3]
            });
            caustic.offsets.push(caustic.cols.len() as u32);
        }
        rows.push(caustic);
    }

    // Diffuse inter-reflection through the wall at y = 0.
    let low_rank = layout.wall.map(|wall_colour| {
        let cam_grid = (12u32, 9u32);
        let proj_grid = (12u32, 9u32);
        let floor_point_of_cam_node = |n: u32| -> Option<V3> {
            let (gx, gy) = (n % cam_grid.0, n / cam_grid.0);
            let px = gx as f32 / (cam_grid.0 - 1) as f32 * w as f32;
            let py = gy as f32 / (cam_grid.1 - 1) as f32 * h as f32;
            cam.hit(px, py, 0.0)
        };
        let proj_node_point = |n: u32| -> V3 {
            let (gx, gy) = (n % proj_grid.0, n / proj_grid.0);
            [
                gx as f32 / (proj_grid.0 - 1) as f32 * layout.floor.0,
                gy as f32 / (proj_grid.1 - 1) as f32 * layout.floor.1,
                0.0,
            ]
        };
        // Wall patches.
        let (nx, nz, wall_h) = (16, 6, 0.5f32);
        let patches: Vec<V3> = (0..nx * nz)
            .map(|i| {
                [
                    ((i % nx) as f32 + 0.5) / nx as f32,
                    0.0,
                    ((i / nx) as f32 + 0.5) / nz as f32 * wall_h,
                ]
            })
            .collect();
        let patch_area = wall_h / (nx * nz) as f32;
        let ff = |x: V3, q: V3| -> f32 {
            let v = sub(q, x);
            let d2 = dot(v, v).max(1e-4);
            let d = d2.sqrt();
            let cos_floor = (v[2] / d).max(0.0);
            let cos_wall = (-v[1] / d).max(0.0);
            cos_floor * cos_wall * patch_area / (std::f32::consts::PI * d2)
        };
        let cn = (cam_grid.0 * cam_grid.1) as usize;
        let pn = (proj_grid.0 * proj_grid.1) as usize;
        let mut kernel = vec![[0.0f32; 3]; cn * pn];
        for ci in 0..cn {
            let Some(xc) = floor_point_of_cam_node(ci as u32) else {
                continue;
            };
            for qi in 0..pn {
                let xp = proj_node_point(qi as u32);
                let mut s = 0.0;
                for &q in &patches {
                    s += ff(xc, q) * ff(xp, q) / patch_area;
                }
                kernel[ci * pn + qi] = wall_colour.map(|c| c * s);
            }
        }
        let a: Vec<Rgb> = seen
            .iter()
            .map(|s| match s.region {
                Region::Floor | Region::Shadow | Region::Caustic => layout
                    .floor_albedo(s.point[0], s.point[1])
                    .map(|v| v * s.ratio * proj_px_area),
                Region::Mirror => layout
                    .floor_albedo(s.point[0], s.point[1])
                    .map(|v| v * s.ratio * proj_px_area * Layout::MIRROR_DIFFUSE),
                _ => [0.0; 3],
            })
            .collect();
        let b: Vec<Rgb> = (0..p.pixels())
            .map(|j| {
                let (x, y) = (
                    ((j % p.width as usize) as f32 + 0.5) / pw,
                    ((j / p.width as usize) as f32 + 0.5) / pw,
                );
                if layout.card.contains(x, y) {
                    Layout::CARD_ALBEDO.map(|v| v * 0.3) // the card's shadowed underside scatters little
                } else if layout.lens.is_some_and(|(r, _, _)| r.contains(x, y)) {
                    [0.0; 3]
                } else {
                    layout.floor_albedo(x, y)
                }
            })
            .collect();
        let mut lr = LowRank {
            cam_grid,
            proj_grid,
            a,
            b,
            kernel,
        };
        // Scale so that under floodlight the inter-reflection is `indirect_strength`
        // of the direct light, averaged over the pixels that see the floor.
        let ones = vec![[1.0f32; 3]; p.pixels()];
        let mut ind = vec![[0.0f32; 3]; (w * h) as usize];
        lr.apply(p, (w, h), &ones, &mut ind);
        let dsum: f64 = rgb.vals.iter().map(|v| (v[0] + v[1] + v[2]) as f64).sum();
        let isum: f64 = ind.iter().map(|v| (v[0] + v[1] + v[2]) as f64).sum();
        if isum > 0.0 {
            let scale = (layout.indirect_strength as f64 * dsum / isum) as f32;
            for k in lr.kernel.iter_mut() {
                *k = k.map(|v| v * scale);
            }
        }
        lr
    });

    CameraTruth {
        width: w,
        height: h,
        rows,
        rgb_rows: Some(rgb),
        low_rank,
        regions,
        by_column: Default::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(kind: SceneKind, cams: usize, pw: u32, cw: u32) -> SimScene {
        SimScene::build(SceneParams {
            kind,
            seed: 7,
            projector: ProjectorSize::new(pw, pw * 3 / 4),
            cameras: (0..cams)
                .map(|i| SimCameraSpec {
                    width: cw,
                    height: cw * 3 / 4,
                    pose: CameraPose::ring(cams, i),
                })
                .collect(),
            psf_sigma_px: 0.8,
            projector_dark_level: 0.0,
            transport_files: vec![],
        })
        .unwrap()
    }

    /// `c^T (T p) == (T^T c)^T p` for random p, c: apply and apply_transpose are one matrix.
    #[test]
    fn transpose_is_the_adjoint_of_apply() {
        for kind in [
            SceneKind::Plane,
            SceneKind::MirrorCaustic,
            SceneKind::DiffuseBox,
        ] {
            let s = scene(kind.clone(), 2, 64, 48);
            let p = s.projector();
            let mut rng = Rng::new(3);
            let pat: Vec<Rgb> = (0..p.pixels())
                .map(|_| [rng.uniform(), rng.uniform(), rng.uniform()])
                .collect();
            for cam in &s.cameras {
                let c: Vec<Rgb> = (0..cam.pixels())
                    .map(|_| [rng.uniform(), rng.uniform(), rng.uniform()])
                    .collect();
                let tp = cam.apply(p, &pat);
                let ttc = cam.apply_transpose(p, &c);
                for ch in 0..3 {
                    let lhs: f64 = tp.iter().zip(&c).map(|(a, b)| (a[ch] * b[ch]) as f64).sum();
                    let rhs: f64 = ttc
                        .iter()
                        .zip(&pat)
                        .map(|(a, b)| (a[ch] * b[ch]) as f64)
                        .sum();
                    assert!(
                        (lhs - rhs).abs() <= 1e-4 * lhs.abs().max(1e-9),
                        "{kind:?} ch {ch}: {lhs} vs {rhs}"
                    );
                }
            }
        }
    }

    #[test]
    fn rows_agree_with_apply_on_a_single_lit_pixel() {
        let s = scene(SceneKind::MirrorCaustic, 1, 64, 48);
        let p = s.projector();
        let cam = &s.cameras[0];
        let k = cam
            .regions
            .iter()
            .position(|&r| r == Region::Mirror)
            .expect("camera sees the mirror");
        let row = cam.row(p, k);
        let (j, v) = *row.iter().max_by(|a, b| a.1[1].total_cmp(&b.1[1])).unwrap();
        let mut pat = vec![[0.0; 3]; p.pixels()];
        pat[j as usize] = [1.0; 3];
        let c = cam.apply(p, &pat);
        for ch in 0..3 {
            assert!((c[k][ch] - v[ch]).abs() < 1e-6);
        }
    }

    #[test]
    fn scenes_have_the_regions_they_promise() {
        let s = scene(SceneKind::MirrorCaustic, 1, 128, 96);
        let cam = &s.cameras[0];
        for r in [
            Region::Floor,
            Region::Card,
            Region::Shadow,
            Region::Mirror,
            Region::Caustic,
        ] {
            assert!(cam.regions.contains(&r), "no {r:?} pixels");
        }
        // Caustic pixels gather many projector pixels; mirror pixels see far-away ones.
        let p = s.projector();
        let caustic = &cam.rows[0];
        let most = (0..cam.pixels())
            .map(|k| caustic.offsets[k + 1] - caustic.offsets[k])
            .max()
            .unwrap();
        assert!(
            most >= 8,
            "caustic pixels gather at most {most} projector pixels"
        );
        let x_of = |j: u32| (j % p.width) as f32;
        let y_of = |j: u32| (j / p.width) as f32;
        let far = (0..cam.pixels())
            .filter(|&k| cam.regions[k] == Region::Mirror)
            .map(|k| {
                let row = cam.row(p, k);
                let (a, b) = (row.first().unwrap().0, row.last().unwrap().0);
                ((x_of(a) - x_of(b)).powi(2) + (y_of(a) - y_of(b)).powi(2)).sqrt()
            })
            .fold(0.0f32, f32::max);
        assert!(
            far > 0.3 * p.width as f32,
            "mirror paths reach only {far} pixels away"
        );
    }
}
