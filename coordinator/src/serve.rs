//! `coordinator serve STORE`: a local web page for interactive relighting.
//!
//! The store's T is read once; the page asks for images over a small HTTP/1.1
//! API (one thread per connection, std only) and does the exposure and tone
//! mapping itself, so those controls cost no round trip. Images travel as
//! little-endian float32 RGB, row-major, their size in `X-Width`/`X-Height`.
//!
//! - `GET /` the page; `GET /api/info` the store (projector, cameras, poses).
//! - `POST /api/dual` body `{"lights": [LIGHT...], "mattes": [CAMERA...]}`: the
//!   dual image (the projector's view) lit by a 4D light field: LIGHT is a light
//!   of a light-field file as JSON (`{"kind": "beam", "camera": 0, "centre":
//!   [40, 30], "radius_px": 4}`, docs/light-fields.md); `mattes` adds the matte
//!   uploaded for each listed camera.
//! - `POST /api/primal` body `{"camera": C, "pattern": P}`: camera C's view
//!   relit by a projector pattern P: `{"kind": "flood"}`, `{"kind": "spot",
//!   "x": X, "y": Y, "radius": R}` (projector pixels) or `{"kind": "matte"}`.
//! - `POST /api/matte/camera/C` or `/api/matte/projector`, body the image as
//!   RGBA8 (sRGB) of that camera's or the projector's size: a matte for the
//!   requests above.
//!
//! Bad requests get 400 with the reason; the server keeps serving.

use anyhow::{Context, Result};
use common::acquisition::Rgb;
use common::io::srgb_decode;
use common::lightfield::{Light, LightField, VirtualProjector};
use common::relight::{self, Reconstruction};
use common::store::Store;
use common::transport::Transport;
use serde::Deserialize;
use std::collections::HashMap;
use std::io::{BufRead, BufReader, Write};
use std::net::{TcpListener, TcpStream};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tracing::{debug, info, warn};

const PAGE: &str = include_str!("serve/index.html");
/// Largest request body (a matte of a 4K camera as RGBA8 fits).
const MAX_BODY: usize = 64 << 20;

#[derive(clap::Args, Debug)]
pub struct ServeArgs {
    /// The store to relight.
    pub store: PathBuf,
    /// Address to serve on (loopback by default: the page has no authentication).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: String,
}

struct State {
    t: Transport,
    vps: Vec<VirtualProjector>,
    names: Vec<String>,
    store: PathBuf,
    /// Uploaded mattes: per camera, and the projector's (key None).
    mattes: Mutex<HashMap<Option<usize>, Vec<Rgb>>>,
}

pub fn serve(a: ServeArgs) -> Result<()> {
    let t0 = Instant::now();
    let store = Store::open(&a.store)?;
    let t = store.read_transport()?;
    let vps = store.virtual_projectors();
    let names = store
        .manifest
        .cameras
        .iter()
        .map(|c| c.name.clone())
        .collect();
    info!(
        cameras = t.cameras.len(),
        entries = t.nnz(),
        load_s = format!("{:.2}", t0.elapsed().as_secs_f64()),
        "store loaded"
    );
    let state = Arc::new(State {
        t,
        vps,
        names,
        store: a.store.clone(),
        mattes: Mutex::new(HashMap::new()),
    });
    let listener =
        TcpListener::bind(&a.listen).with_context(|| format!("listening on {}", a.listen))?;
    let addr = listener.local_addr()?;
    // Tests and scripts read this line for the address.
    println!("serving {} at http://{addr}/", a.store.display());
    let _ = std::io::stdout().flush();
    for conn in listener.incoming() {
        let Ok(conn) = conn else { continue };
        let state = state.clone();
        std::thread::spawn(move || {
            if let Err(e) = connection(conn, &state) {
                debug!("connection: {e}");
            }
        });
    }
    Ok(())
}

struct Request {
    method: String,
    path: String,
    body: Vec<u8>,
}

struct Response {
    status: u16,
    content_type: &'static str,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

fn error(status: u16, message: impl Into<String>) -> Response {
    Response {
        status,
        content_type: "text/plain; charset=utf-8",
        headers: Vec::new(),
        body: message.into().into_bytes(),
    }
}

/// Serves requests on one connection (keep-alive) until it closes.
fn connection(conn: TcpStream, state: &State) -> std::io::Result<()> {
    let mut reader = BufReader::new(conn.try_clone()?);
    let mut out = conn;
    loop {
        let req = match read_request(&mut reader) {
            Ok(Some(r)) => r,
            Ok(None) => return Ok(()),
            Err(e) => {
                write_response(&mut out, &error(400, e))?;
                return Ok(());
            }
        };
        let t = Instant::now();
        let resp = route(&req, state);
        debug!(method = %req.method, path = %req.path, status = resp.status,
            ms = format!("{:.1}", t.elapsed().as_secs_f64() * 1e3), "request");
        if resp.status >= 400 {
            warn!(path = %req.path, "{}", String::from_utf8_lossy(&resp.body));
        }
        write_response(&mut out, &resp)?;
    }
}

fn read_request(r: &mut impl BufRead) -> Result<Option<Request>, String> {
    let mut line = String::new();
    match r.read_line(&mut line) {
        Ok(0) => return Ok(None),
        Ok(_) => {}
        Err(e) => return Err(e.to_string()),
    }
    let mut parts = line.split_whitespace();
    let (Some(method), Some(path)) = (parts.next(), parts.next()) else {
        return Err(format!("malformed request line {line:?}"));
    };
    let (method, path) = (method.to_string(), path.to_string());
    let mut length = 0usize;
    loop {
        let mut h = String::new();
        if r.read_line(&mut h).map_err(|e| e.to_string())? == 0 {
            return Err("the headers ended early".into());
        }
        let h = h.trim_end();
        if h.is_empty() {
            break;
        }
        if let Some((k, v)) = h.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                length = v
                    .trim()
                    .parse()
                    .map_err(|_| format!("Content-Length {v:?}"))?;
            }
        }
    }
    if length > MAX_BODY {
        return Err(format!(
            "a body of {length} bytes is over the limit of {MAX_BODY}"
        ));
    }
    let mut body = vec![0u8; length];
    r.read_exact(&mut body).map_err(|e| e.to_string())?;
    Ok(Some(Request { method, path, body }))
}

fn write_response(w: &mut impl Write, r: &Response) -> std::io::Result<()> {
    let reason = match r.status {
        200 => "OK",
        204 => "No Content",
        400 => "Bad Request",
        404 => "Not Found",
        405 => "Method Not Allowed",
        _ => "Error",
    };
    let mut head = format!(
        "HTTP/1.1 {} {reason}\r\nContent-Type: {}\r\nContent-Length: {}\r\nCache-Control: no-store\r\n",
        r.status,
        r.content_type,
        r.body.len()
    );
    for (k, v) in &r.headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    w.write_all(head.as_bytes())?;
    w.write_all(&r.body)?;
    w.flush()
}

fn route(req: &Request, s: &State) -> Response {
    let path = req.path.split('?').next().unwrap_or("");
    let result = match (req.method.as_str(), path) {
        ("GET", "/") | ("GET", "/index.html") => Ok(Response {
            status: 200,
            content_type: "text/html; charset=utf-8",
            headers: Vec::new(),
            body: PAGE.as_bytes().to_vec(),
        }),
        ("GET", "/api/info") => Ok(info(s)),
        ("POST", "/api/dual") => dual(s, &req.body),
        ("POST", "/api/primal") => primal(s, &req.body),
        ("POST", p) if p.starts_with("/api/matte/") => {
            matte(s, &p["/api/matte/".len()..], &req.body)
        }
        (_, "/" | "/api/info" | "/api/dual" | "/api/primal") => {
            return error(405, format!("{} {path}: wrong method", req.method))
        }
        _ => return error(404, format!("{path}: no such page")),
    };
    result.unwrap_or_else(|e| error(400, e))
}

fn info(s: &State) -> Response {
    let p = s.t.projector;
    let cameras: Vec<serde_json::Value> = s
        .vps
        .iter()
        .zip(&s.names)
        .zip(&s.t.cameras)
        .map(|((v, name), c)| {
            serde_json::json!({
                "name": name,
                "width": v.width,
                "height": v.height,
                "pose": v.pose,
                "entries": c.nnz(),
            })
        })
        .collect();
    let body = serde_json::json!({
        "store": s.store.display().to_string(),
        "projector": [p.width, p.height],
        "cameras": cameras,
    });
    json(&body)
}

fn json(v: &serde_json::Value) -> Response {
    Response {
        status: 200,
        content_type: "application/json",
        headers: Vec::new(),
        body: serde_json::to_vec(v).expect("JSON"),
    }
}

/// An image as float32 RGB.
fn image(width: u32, height: u32, px: &[Rgb], t: Instant) -> Response {
    let mut body = Vec::with_capacity(px.len() * 12);
    for v in px {
        for c in v {
            body.extend_from_slice(&c.to_le_bytes());
        }
    }
    Response {
        status: 200,
        content_type: "application/octet-stream",
        headers: vec![
            ("X-Width".into(), width.to_string()),
            ("X-Height".into(), height.to_string()),
            (
                "X-Compute-Ms".into(),
                format!("{:.1}", t.elapsed().as_secs_f64() * 1e3),
            ),
        ],
        body,
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DualRequest {
    #[serde(default)]
    lights: Vec<Light>,
    #[serde(default)]
    mattes: Vec<usize>,
}

fn dual(s: &State, body: &[u8]) -> Result<Response, String> {
    let t = Instant::now();
    let req: DualRequest =
        serde_json::from_slice(body).map_err(|e| format!("dual request: {e}"))?;
    if req.lights.iter().any(|l| matches!(l, Light::Image { .. })) {
        return Err("dual request: an image light names a file; upload a matte instead".into());
    }
    let lf = LightField { lights: req.lights };
    let mut patterns = lf.patterns(&s.vps, 0)?;
    let mattes = s.mattes.lock().unwrap();
    for &c in &req.mattes {
        let m = mattes
            .get(&Some(c))
            .ok_or_else(|| format!("no matte uploaded for camera {c}"))?;
        let p = patterns
            .get_mut(c)
            .ok_or_else(|| format!("camera {c}: the store has {}", s.vps.len()))?;
        let p = p.get_or_insert_with(|| vec![[0.0; 3]; m.len()]);
        for (a, b) in p.iter_mut().zip(m) {
            for k in 0..3 {
                a[k] += b[k];
            }
        }
    }
    drop(mattes);
    let lights: Vec<Option<&[Rgb]>> = patterns.iter().map(|p| p.as_deref()).collect();
    let img = relight::dual_image(&s.t, &lights, Reconstruction::Bicubic);
    let p = s.t.projector;
    Ok(image(p.width, p.height, &img, t))
}

#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
enum ProjectorPattern {
    Flood,
    Spot { x: f32, y: f32, radius: f32 },
    Matte,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PrimalRequest {
    camera: usize,
    pattern: ProjectorPattern,
}

fn primal(s: &State, body: &[u8]) -> Result<Response, String> {
    let t = Instant::now();
    let req: PrimalRequest =
        serde_json::from_slice(body).map_err(|e| format!("primal request: {e}"))?;
    let cam = s.t.cameras.get(req.camera).ok_or_else(|| {
        format!(
            "camera {}: the store has cameras 0..{}",
            req.camera,
            s.t.cameras.len()
        )
    })?;
    let p = s.t.projector;
    let pattern: Vec<Rgb> = match req.pattern {
        ProjectorPattern::Flood => vec![[1.0; 3]; p.pixels()],
        ProjectorPattern::Spot { x, y, radius } => {
            let r2 = radius.max(0.5).powi(2);
            (0..p.pixels())
                .map(|i| {
                    let (px, py) = (
                        (i as u32 % p.width) as f32 + 0.5,
                        (i as u32 / p.width) as f32 + 0.5,
                    );
                    let on = (px - x).powi(2) + (py - y).powi(2) <= r2;
                    [on as u8 as f32; 3]
                })
                .collect()
        }
        ProjectorPattern::Matte => s
            .mattes
            .lock()
            .unwrap()
            .get(&None)
            .cloned()
            .ok_or("no projector matte uploaded")?,
    };
    let img = relight::primal(cam, &pattern, p, Reconstruction::Bicubic);
    Ok(image(cam.width, cam.height, &img, t))
}

fn matte(s: &State, target: &str, body: &[u8]) -> Result<Response, String> {
    let (key, w, h) = if target == "projector" {
        (None, s.t.projector.width, s.t.projector.height)
    } else if let Some(c) = target.strip_prefix("camera/") {
        let c: usize = c.parse().map_err(|_| format!("matte target {target:?}"))?;
        let v = s
            .vps
            .get(c)
            .ok_or_else(|| format!("camera {c}: the store has {}", s.vps.len()))?;
        (Some(c), v.width, v.height)
    } else {
        return Err(format!(
            "matte target {target:?}: want camera/N or projector"
        ));
    };
    let want = w as usize * h as usize * 4;
    if body.len() != want {
        return Err(format!(
            "a matte for {target} is {w}x{h} RGBA8 ({want} bytes), got {} bytes",
            body.len()
        ));
    }
    let px: Vec<Rgb> = body
        .chunks_exact(4)
        .map(|p| {
            let a = p[3] as f32 / 255.0;
            [0, 1, 2].map(|k| srgb_decode(p[k] as f32 / 255.0) * a)
        })
        .collect();
    s.mattes.lock().unwrap().insert(key, px);
    Ok(Response {
        status: 204,
        content_type: "text/plain",
        headers: Vec::new(),
        body: Vec::new(),
    })
}
