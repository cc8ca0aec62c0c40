//! Rendering a camera's view of one projector frame.
//!
//! A frame's light is a binary raster over the projector's dark level, so
//! `T (dark 1 + r) = dark (T 1) + T r`: with `T 1` kept once per camera, a frame
//! costs the transport of the pixels it lights (read by columns) rather than the
//! whole matrix. Fine levels light a few pixels in a million; at 1024 x 768 this
//! is what makes the paper's pixel-by-pixel levels simulable at all. Frames that
//! light a large share of the projector use the row-wise product instead; both
//! compute the same matrix product (to float rounding).

use super::scene::{add, CameraTruth, LowRank};
use crate::acquisition::Rgb;
use crate::geometry::ProjectorSize;

/// The light a projector emits for one frame: every pixel its dark level, and
/// each lit pixel its raster value more.
#[derive(Clone, Debug, PartialEq)]
pub struct Light {
    pub pixels: usize,
    pub dark: f32,
    /// (projector pixel, raster value) of every lit pixel, ascending.
    pub lit: Vec<(u32, f32)>,
    /// The light as an image, made once for all cameras of a dense frame.
    image: std::sync::OnceLock<Vec<Rgb>>,
}

impl Light {
    /// The light of a raster (`raster[j]` > 0 lights pixel `j` that much).
    pub fn of_raster(raster: &[u8], dark: f32) -> Light {
        let lit = raster
            .iter()
            .enumerate()
            .filter(|(_, &v)| v != 0)
            .map(|(j, &v)| (j as u32, v as f32))
            .collect();
        Light {
            pixels: raster.len(),
            dark,
            lit,
            image: Default::default(),
        }
    }

    /// The emitted light as an image, one RGB value per projector pixel.
    pub fn image(&self) -> &[Rgb] {
        self.image.get_or_init(|| {
            let mut out = vec![[self.dark; 3]; self.pixels];
            for &(j, v) in &self.lit {
                out[j as usize] = [v + self.dark; 3];
            }
            out
        })
    }

    /// Whether reading the lit pixels' columns beats the row-wise product: a
    /// column is scattered on one thread, the rows are gathered on all of them.
    fn sparse(&self) -> bool {
        self.lit.len() * 8 <= self.pixels
    }
}

/// One sparse component of a camera's transport stored by columns.
#[derive(Clone, Debug, Default)]
struct ColumnPart<V> {
    offsets: Vec<u64>,
    rows: Vec<u32>,
    vals: Vec<V>,
}

impl<V: Copy + Default> ColumnPart<V> {
    /// Transposes rows (`offsets`, `cols`, one value per entry) of a matrix with
    /// `columns` columns.
    fn of_rows<O: Copy + Into<u64>>(
        offsets: &[O],
        cols: &[u32],
        vals: &[V],
        columns: usize,
    ) -> Self {
        let mut start = vec![0u64; columns + 1];
        for &c in cols {
            start[c as usize + 1] += 1;
        }
        for j in 0..columns {
            start[j + 1] += start[j];
        }
        let mut next = start.clone();
        let mut rows = vec![0u32; cols.len()];
        let mut out = vec![V::default(); cols.len()];
        for k in 0..offsets.len().saturating_sub(1) {
            let (a, b) = (offsets[k].into() as usize, offsets[k + 1].into() as usize);
            for i in a..b {
                let at = &mut next[cols[i] as usize];
                rows[*at as usize] = k as u32;
                out[*at as usize] = vals[i];
                *at += 1;
            }
        }
        ColumnPart {
            offsets: start,
            rows,
            vals: out,
        }
    }

    fn column(&self, j: u32) -> impl Iterator<Item = (usize, V)> + '_ {
        let (a, b) = (
            self.offsets[j as usize] as usize,
            self.offsets[j as usize + 1] as usize,
        );
        self.rows[a..b]
            .iter()
            .zip(&self.vals[a..b])
            .map(|(&k, &v)| (k as usize, v))
    }
}

/// What a camera keeps to render sparse frames: its sparse components by
/// columns and `T 1`. Built on the first sparse frame.
#[derive(Clone, Debug, Default)]
pub struct Columns {
    colour: Vec<ColumnPart<f32>>,
    rgb: Option<ColumnPart<Rgb>>,
    ones: Vec<Rgb>,
}

impl Columns {
    fn build(cam: &CameraTruth, p: ProjectorSize) -> Columns {
        let n = p.pixels();
        let colour = cam
            .rows
            .iter()
            .map(|r| ColumnPart::of_rows(&r.offsets, &r.cols, &r.weights, n))
            .collect();
        let rgb = cam
            .rgb_rows
            .as_ref()
            .map(|r| ColumnPart::of_rows(&r.offsets, &r.cols, &r.vals, n));
        let ones = cam.apply(p, &vec![[1.0; 3]; n]);
        let c = Columns { colour, rgb, ones };
        tracing::debug!(
            camera_pixels = cam.pixels(),
            entries = c.entries(),
            mb = c.bytes() as f64 / 1e6,
            "simulated transport by columns"
        );
        c
    }

    fn entries(&self) -> usize {
        self.colour.iter().map(|c| c.rows.len()).sum::<usize>()
            + self.rgb.as_ref().map_or(0, |c| c.rows.len())
    }

    fn bytes(&self) -> usize {
        let part = |offsets: usize, entries: usize, val: usize| offsets * 8 + entries * (4 + val);
        self.colour
            .iter()
            .map(|c| part(c.offsets.len(), c.rows.len(), 4))
            .sum::<usize>()
            + self
                .rgb
                .as_ref()
                .map_or(0, |c| part(c.offsets.len(), c.rows.len(), 12))
            + self.ones.len() * 12
    }
}

impl CameraTruth {
    /// `T_true` applied to the light of one frame: the radiance this camera sees.
    pub fn render(&self, p: ProjectorSize, light: &Light) -> Vec<Rgb> {
        assert_eq!(light.pixels, p.pixels());
        if !light.sparse() {
            return self.apply(p, light.image());
        }
        let cols = self.by_column.get_or_init(|| Columns::build(self, p));
        let mut out: Vec<Rgb> = cols
            .ones
            .iter()
            .map(|o| o.map(|v| v * light.dark))
            .collect();
        for (part, rows) in cols.colour.iter().zip(&self.rows) {
            for &(j, v) in &light.lit {
                for (k, w) in part.column(j) {
                    add(&mut out[k], rows.colour[k], w * v);
                }
            }
        }
        if let Some(part) = &cols.rgb {
            for &(j, v) in &light.lit {
                for (k, t) in part.column(j) {
                    add(&mut out[k], t, v);
                }
            }
        }
        if let Some(lr) = &self.low_rank {
            let proj = lr.project_sparse(p, &light.lit);
            lr.expand(&proj, (self.width, self.height), &mut out);
        }
        out
    }
}

impl LowRank {
    /// The projector-node coefficients of a pattern that lights only `lit`.
    fn project_sparse(&self, p: ProjectorSize, lit: &[(u32, f32)]) -> Vec<Rgb> {
        let mut acc = vec![[0.0f32; 3]; self.proj_nodes()];
        for &(j, v) in lit {
            let b = self.b[j as usize];
            for (q, w) in Self::weights(self.proj_grid, p.width, p.height, j as usize) {
                add(&mut acc[q], b, w * v);
            }
        }
        acc
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{CameraPose, SceneKind, SceneParams, SimCameraSpec, SimScene};

    fn scene(kind: SceneKind) -> SimScene {
        let p = ProjectorSize::new(64, 48);
        SimScene::build(SceneParams {
            kind,
            seed: 3,
            projector: p,
            cameras: vec![SimCameraSpec {
                width: 40,
                height: 30,
                pose: CameraPose::ring(1, 0),
            }],
            psf_sigma_px: 0.7,
            projector_dark_level: 0.01,
            transport_files: Vec::new(),
        })
        .unwrap()
    }

    /// A sparse frame rendered by columns equals the row-wise product of its
    /// image, for every component a scene has (rows, RGB rows, low rank).
    #[test]
    fn a_sparse_frame_renders_as_the_product_of_its_image() {
        for kind in [
            SceneKind::Plane,
            SceneKind::MirrorCaustic,
            SceneKind::DiffuseBox,
        ] {
            let s = scene(kind.clone());
            let p = s.projector();
            let cam = &s.cameras[0];
            let mut raster = vec![0u8; p.pixels()];
            for j in (5..p.pixels()).step_by(97) {
                raster[j] = 1;
            }
            raster[p.pixels() / 2 + 20] = 3;
            let light = Light::of_raster(&raster, 0.01);
            assert!(light.sparse());
            let by_columns = cam.render(p, &light);
            let by_rows = cam.apply(p, light.image());
            let scale = by_rows.iter().flatten().fold(0.0f32, |m, v| m.max(*v));
            assert!(scale > 0.0, "{kind:?} is dark");
            for (k, (a, b)) in by_columns.iter().zip(&by_rows).enumerate() {
                for c in 0..3 {
                    assert!(
                        (a[c] - b[c]).abs() <= 1e-5 * scale,
                        "{kind:?} pixel {k} channel {c}: {} by columns, {} by rows",
                        a[c],
                        b[c]
                    );
                }
            }
        }
    }

    #[test]
    fn a_light_is_its_raster_over_the_dark_level() {
        let light = Light::of_raster(&[0, 1, 0, 2], 0.25);
        assert_eq!(light.lit, vec![(1, 1.0), (3, 2.0)]);
        assert_eq!(light.image(), &[[0.25; 3], [1.25; 3], [0.25; 3], [2.25; 3]]);
    }
}
