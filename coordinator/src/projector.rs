//! The projector driver for a real projector: a borderless window the
//! projector's size at the projector output's position in the X screen
//! (`display.window`), above everything (override-redirect, so no window
//! manager moves or decorates it).
//!
//! A thread of its own receives the same schedule the agents do (level plans
//! and every frame showing), waits for each showing's display start and draws
//! the pattern; the showing's presentation time is when the X server has
//! processed the image (a round trip after the last strip). The rig's
//! `timing.settle_us` covers the rest of the way to light on the scene: the
//! display's scan-out and the projector's response (a DLP colour wheel, an
//! LCD's rise time). A presentation later than the settle time is warned of.
//!
//! Drive levels: patterns are binary, so a lit pixel is sent as
//! `drive(white)` and a dark one as `drive(black)`, through the projector's
//! gamma. The projector's black level (the light a black pixel still
//! emits) is not corrected here: the calibration's dark frames are taken
//! with the projector on and showing black, so it is measured and removed with
//! the camera's own black level.

use anyhow::{anyhow, bail, Context, Result};
use common::config::WindowConfig;
use common::geometry::ProjectorSize;
use common::net::now_ns;
use common::pattern::Pattern;
use common::wire::{CoordinatorMessage, FrameSchedule};
use std::collections::HashMap;
use std::sync::mpsc;
use std::time::Duration;
use tracing::{debug, warn};
use x11rb::connection::{Connection, RequestConnection};
use x11rb::protocol::xproto::{
    ConnectionExt as _, CreateGCAux, CreateWindowAux, ImageFormat, ImageOrder, WindowClass,
};
use x11rb::rust_connection::RustConnection;

/// An open projector window (X11).
pub struct Window {
    conn: RustConnection,
    window: u32,
    gc: u32,
    depth: u8,
    size: ProjectorSize,
    /// Bytes of one pixel in the order the server wants (BGRX or XRGB).
    lsb_first: bool,
    rows_per_request: usize,
    cfg: WindowConfig,
    raster: Vec<u8>,
    image: Vec<u8>,
}

impl Window {
    pub fn open(cfg: &WindowConfig, size: ProjectorSize) -> Result<Window> {
        let display = (!cfg.x_display.is_empty()).then_some(cfg.x_display.as_str());
        let (conn, screen_num) = x11rb::connect(display).with_context(|| {
            format!(
                "connecting to the X display {} for the projector window",
                display.map_or("$DISPLAY".to_string(), |d| format!("'{d}'"))
            )
        })?;
        let setup = conn.setup();
        let screen = &setup.roots[screen_num];
        let depth = screen.root_depth;
        let format = setup
            .pixmap_formats
            .iter()
            .find(|f| f.depth == depth)
            .ok_or_else(|| anyhow!("the X server lists no pixmap format for depth {depth}"))?;
        if format.bits_per_pixel != 32 || depth < 24 {
            bail!(
                "the X screen is depth {depth} at {} bits per pixel; the projector window needs true colour at 32 bits per pixel",
                format.bits_per_pixel
            );
        }
        if cfg.x + size.width as i32 > screen.width_in_pixels as i32
            || cfg.y + size.height as i32 > screen.height_in_pixels as i32
            || cfg.x < 0
            || cfg.y < 0
        {
            bail!(
                "display.window: a {}x{} projector at ({}, {}) does not fit the X screen of {}x{}",
                size.width,
                size.height,
                cfg.x,
                cfg.y,
                screen.width_in_pixels,
                screen.height_in_pixels
            );
        }
        let lsb_first = setup.image_byte_order == ImageOrder::LSB_FIRST;
        let window = conn.generate_id()?;
        conn.create_window(
            x11rb::COPY_DEPTH_FROM_PARENT,
            window,
            screen.root,
            cfg.x as i16,
            cfg.y as i16,
            size.width as u16,
            size.height as u16,
            0,
            WindowClass::INPUT_OUTPUT,
            0,
            &CreateWindowAux::new()
                .override_redirect(1)
                .background_pixel(screen.black_pixel),
        )?;
        let gc = conn.generate_id()?;
        conn.create_gc(gc, window, &CreateGCAux::new())?;
        conn.map_window(window)?;
        conn.get_input_focus()?.reply()?;
        // PutImage requests in strips under the server's request size.
        let max = conn.maximum_request_bytes().saturating_sub(64);
        let rows_per_request = (max / (size.width as usize * 4)).max(1);
        debug!(
            rows_per_request,
            depth, lsb_first, "projector window open on {}", cfg.x_display
        );
        Ok(Window {
            conn,
            window,
            gc,
            depth,
            size,
            lsb_first,
            rows_per_request,
            cfg: cfg.clone(),
            raster: vec![0; size.pixels()],
            image: vec![0; size.pixels() * 4],
        })
    }

    /// Draws `pattern` and returns when the X server has it (ns, Unix epoch).
    pub fn present(&mut self, pattern: &Pattern) -> Result<u64> {
        pattern.rasterize(self.size, &mut self.raster);
        let on = self.cfg.drive(self.cfg.white);
        let off = self.cfg.drive(self.cfg.black);
        for (px, &lit) in self.image.chunks_exact_mut(4).zip(&self.raster) {
            let v = if lit != 0 { on } else { off };
            // Grey: B, G, R, X in either byte order.
            px.copy_from_slice(&[v, v, v, 0]);
            if !self.lsb_first {
                px.reverse();
            }
        }
        self.draw()
    }

    fn draw(&mut self) -> Result<u64> {
        let w = self.size.width as usize;
        let stride = w * 4;
        let mut y = 0;
        while y < self.size.height as usize {
            let rows = self.rows_per_request.min(self.size.height as usize - y);
            self.conn.put_image(
                ImageFormat::Z_PIXMAP,
                self.window,
                self.gc,
                w as u16,
                rows as u16,
                0,
                y as i16,
                0,
                self.depth,
                &self.image[y * stride..(y + rows) * stride],
            )?;
            y += rows;
        }
        // A round trip: every request before it has been processed.
        self.conn.get_input_focus()?.reply()?;
        Ok(now_ns())
    }
}

/// The window on a thread of its own, fed the capture's schedule.
pub struct WindowProjector {
    tx: mpsc::Sender<CoordinatorMessage>,
    thread: std::thread::JoinHandle<HashMap<(u64, u32), u64>>,
}

impl WindowProjector {
    /// `settle_us`: the rig's settle time; a presentation later than that
    /// after its display start is warned of (cameras may see the old pattern).
    pub fn open(
        cfg: &WindowConfig,
        size: ProjectorSize,
        settle_us: u64,
    ) -> Result<WindowProjector> {
        let mut window = Window::open(cfg, size)?;
        window.present(&Pattern::Dark)?;
        let (tx, rx) = mpsc::channel::<CoordinatorMessage>();
        let thread = std::thread::Builder::new()
            .name("projector".into())
            .spawn(move || {
                let mut presented = HashMap::new();
                let mut plan = None;
                for m in rx {
                    match m {
                        CoordinatorMessage::Level(p) => plan = Some(p),
                        CoordinatorMessage::Frame(f) => {
                            match show(&mut window, &f, plan.as_ref(), settle_us) {
                                Ok(t) => {
                                    presented.insert((f.frame_id, f.attempt), t);
                                }
                                Err(e) => warn!(frame = f.frame_id, "projector: {e:#}"),
                            }
                        }
                        CoordinatorMessage::Finish | CoordinatorMessage::Abort { .. } => break,
                        _ => {}
                    }
                }
                let _ = window.present(&Pattern::Dark);
                presented
            })?;
        Ok(WindowProjector { tx, thread })
    }

    pub fn send(&self, m: CoordinatorMessage) {
        let _ = self.tx.send(m);
    }

    /// Stops the window; the presentation time of every showing.
    pub fn close(self) -> HashMap<(u64, u32), u64> {
        let _ = self.tx.send(CoordinatorMessage::Finish);
        self.thread.join().unwrap_or_default()
    }
}

/// Waits for the showing's display start, then draws it.
fn show(
    window: &mut Window,
    f: &FrameSchedule,
    plan: Option<&common::acquisition::LevelPlan>,
    settle_us: u64,
) -> Result<u64> {
    let pattern = f.pattern_in(plan).map_err(|e| anyhow!(e))?.clone();
    let now = now_ns();
    if f.display_start_ns > now {
        std::thread::sleep(Duration::from_nanos(f.display_start_ns - now));
    }
    let t = window.present(&pattern)?;
    let late_us = t.saturating_sub(f.display_start_ns) / 1000;
    if late_us > settle_us {
        warn!(
            frame = f.frame_id,
            attempt = f.attempt,
            late_us,
            settle_us,
            "pattern on screen later than the settle time allows"
        );
    } else {
        debug!(frame = f.frame_id, late_us, "presented");
    }
    Ok(t)
}

/// `coordinator project`: patterns from stdin onto the projector window.
pub fn project(config: &std::path::Path, x_display: Option<String>, hold_s: f64) -> Result<()> {
    use std::io::BufRead;
    let cfg = common::config::RigConfig::load(config)?;
    let mut wcfg = cfg.display.window.clone();
    if let Some(d) = x_display {
        wcfg.x_display = d;
    }
    let mut window = Window::open(&wcfg, cfg.projector_size())?;
    for (n, line) in std::io::stdin().lock().lines().enumerate() {
        let line = line?;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let pattern = match line {
            "flood" => Pattern::Flood,
            "dark" => Pattern::Dark,
            json => serde_json::from_str::<Pattern>(json)
                .with_context(|| format!("stdin line {}: not flood, dark or a pattern", n + 1))?,
        };
        pattern
            .check(cfg.projector_size())
            .map_err(|e| anyhow!("stdin line {}: {e}", n + 1))?;
        let t = window.present(&pattern)?;
        println!("presented {t}");
        use std::io::Write;
        std::io::stdout().flush()?;
    }
    std::thread::sleep(Duration::from_secs_f64(hold_s.max(0.0)));
    Ok(())
}
