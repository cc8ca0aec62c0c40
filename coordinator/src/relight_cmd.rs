//! `coordinator relight` and `coordinator export`: images from a store (dual
//! images under the floodlight or a 4D light field, primal relighting of a
//! camera's view) and scipy exports of one camera's T.

use anyhow::{bail, Context, Result};
use common::acquisition::Rgb;
use common::io::{write_exr, write_npy_image, write_png, PngOptions, RgbImage, ToneMap};
use common::lightfield::{read_matte, LightField, VirtualProjector};
use common::npz::{write_npz, Channels};
use common::relight::{self, Reconstruction};
use common::store::Store;
use std::path::{Path, PathBuf};

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum ToneMapArg {
    Linear,
    Srgb,
    Reinhard,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum ReconArg {
    Bicubic,
    Box,
}

#[derive(clap::Args, Debug)]
pub struct RelightArgs {
    /// The store.
    pub store: PathBuf,
    /// Output image: .png (tone-mapped), .exr or .npy (linear float). A swept
    /// beam writes one image per step: NAME-000.png, NAME-001.png, ...
    #[arg(long)]
    pub out: PathBuf,
    /// The dual image lit by these virtual projectors (cameras), each a uniform
    /// white light; all cameras by default.
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<usize>,
    /// Light the dual image with a 4D light field (TOML, docs/light-fields.md).
    #[arg(long, conflicts_with_all = ["cameras", "primal"])]
    pub light_field: Option<PathBuf>,
    /// Relight this camera's (primal) view instead.
    #[arg(long)]
    pub primal: Option<usize>,
    /// The projector pattern for --primal: PNG (sRGB) or .npy of the projector's
    /// size; the floodlit projector by default.
    #[arg(long, requires = "primal")]
    pub pattern: Option<PathBuf>,
    /// Exposure in stops (x 2^stops), for every format.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub exposure: f32,
    /// PNG: scale so that this luminance percentile maps to white (0 turns it off).
    #[arg(long, default_value_t = 0.99)]
    pub auto_exposure: f32,
    /// PNG tone map.
    #[arg(long, value_enum, default_value = "srgb")]
    pub tonemap: ToneMapArg,
    /// PNG with 16 bits per sample.
    #[arg(long)]
    pub sixteen_bit: bool,
    /// How coarse levels are brought to projector resolution.
    #[arg(long, value_enum, default_value = "bicubic")]
    pub reconstruction: ReconArg,
}

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// The store.
    pub store: PathBuf,
    /// The camera (rig camera index) to export.
    #[arg(long)]
    pub camera: usize,
    /// Export format (npz: scipy.sparse.load_npz).
    #[arg(long, default_value = "npz")]
    pub format: String,
    /// Output file.
    #[arg(long)]
    pub out: PathBuf,
    /// r, g, b (rows = camera pixels) or rgb (rows = 3 * pixel + channel).
    #[arg(long, default_value = "rgb")]
    pub channel: String,
    /// Refuse exports with more entries than this.
    #[arg(long, default_value_t = 200_000_000)]
    pub max_nnz: u64,
}

fn image(w: u32, h: u32, data: Vec<Rgb>) -> RgbImage {
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn write_image(path: &Path, img: &RgbImage, a: &RelightArgs) -> Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let scale = 2f32.powf(a.exposure);
    match ext.as_str() {
        "png" => {
            let opts = PngOptions {
                exposure_stops: a.exposure,
                auto_percentile: (a.auto_exposure > 0.0).then_some(a.auto_exposure),
                tone_map: match a.tonemap {
                    ToneMapArg::Linear => ToneMap::Linear,
                    ToneMapArg::Srgb => ToneMap::Srgb,
                    ToneMapArg::Reinhard => ToneMap::Reinhard,
                },
                sixteen_bit: a.sixteen_bit,
            };
            write_png(path, img, &opts)?
        }
        "exr" | "npy" => {
            let scaled = image(
                img.width,
                img.height,
                img.data.iter().map(|v| v.map(|x| x * scale)).collect(),
            );
            if ext == "exr" {
                write_exr(path, &scaled)?
            } else {
                write_npy_image(path, &scaled)?
            }
        }
        _ => bail!(
            "--out {}: the extension says the format: .png, .exr or .npy",
            path.display()
        ),
    }
    Ok(())
}

fn stepped(path: &Path, step: u32) -> PathBuf {
    let stem = path.file_stem().and_then(|s| s.to_str()).unwrap_or("out");
    let ext = path.extension().and_then(|s| s.to_str()).unwrap_or("png");
    path.with_file_name(format!("{stem}-{step:03}.{ext}"))
}

pub fn relight(a: RelightArgs) -> Result<()> {
    let store = Store::open(&a.store)?;
    let t = store.read_transport()?;
    let p = t.projector;
    let recon = match a.reconstruction {
        ReconArg::Bicubic => Reconstruction::Bicubic,
        ReconArg::Box => Reconstruction::Box,
    };
    let n = t.cameras.len();
    if let Some(c) = a.primal {
        let cam = t
            .cameras
            .get(c)
            .with_context(|| format!("--primal {c}: the store has cameras 0..{n}"))?;
        let pattern: Vec<Rgb> = match &a.pattern {
            Some(path) => read_matte(path, p.width, p.height).map_err(anyhow::Error::msg)?,
            None => vec![[1.0; 3]; p.pixels()],
        };
        let img = image(
            cam.width,
            cam.height,
            relight::primal(cam, &pattern, p, recon),
        );
        write_image(&a.out, &img, &a)?;
        eprintln!("wrote {} (camera {c} relit)", a.out.display());
        return Ok(());
    }
    let lf = match &a.light_field {
        Some(path) => LightField::load(path).map_err(anyhow::Error::msg)?,
        None => {
            for &c in &a.cameras {
                if c >= n {
                    bail!("--cameras: camera {c}; the store has cameras 0..{n}");
                }
            }
            LightField {
                lights: vec![common::lightfield::Light::Flood {
                    cameras: a.cameras.clone(),
                    colour: [1.0; 3],
                }],
            }
        }
    };
    let vps: Vec<VirtualProjector> = store.virtual_projectors();
    let steps = lf.steps();
    for step in 0..steps {
        let patterns = lf.patterns(&vps, step).map_err(anyhow::Error::msg)?;
        let lights: Vec<Option<&[Rgb]>> = patterns.iter().map(|p| p.as_deref()).collect();
        let dual = relight::dual_image(&t, &lights, recon);
        let out = if steps > 1 {
            stepped(&a.out, step)
        } else {
            a.out.clone()
        };
        write_image(&out, &image(p.width, p.height, dual), &a)?;
        eprintln!("wrote {}", out.display());
    }
    Ok(())
}

pub fn export(a: ExportArgs) -> Result<()> {
    if a.format != "npz" {
        bail!("--format {}: the export formats are: npz", a.format);
    }
    let ch = match a.channel.as_str() {
        "rgb" => Channels::Rgb,
        "r" => Channels::One(0),
        "g" => Channels::One(1),
        "b" => Channels::One(2),
        other => bail!("--channel {other}: r, g, b or rgb"),
    };
    let store = Store::open(&a.store)?;
    let t = store.read_transport()?;
    let n = t.cameras.len();
    let cam = t
        .cameras
        .get(a.camera)
        .with_context(|| format!("--camera {}: the store has cameras 0..{n}", a.camera))?;
    let nnz = write_npz(&a.out, cam, t.projector, ch, a.max_nnz).map_err(anyhow::Error::msg)?;
    eprintln!(
        "wrote {}: camera {} T at projector resolution, {} x {} pixels, {nnz} entries",
        a.out.display(),
        a.camera,
        t.projector.width,
        t.projector.height
    );
    Ok(())
}
