//! The projector window under Xvfb: `coordinator project` shows patterns on
//! an X screen, `xwd` (an X client of its own) takes a screenshot, and the
//! screenshot's projector rectangle equals the pattern, pixel for pixel.

use common::geometry::{BlockGrid, ProjectorSize};
use common::pattern::Pattern;
use e2e::{bin, small_rig, TempDir};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

struct Xvfb(Child);
impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// An X server on a display number it picks itself (`-displayfd`: free of
/// races with other tests), screen `w` x `h`.
fn xvfb(w: u32, h: u32) -> (Xvfb, String) {
    let mut child = Command::new("Xvfb")
        .args([
            "-displayfd",
            "1",
            "-screen",
            "0",
            &format!("{w}x{h}x24"),
            "-nolisten",
            "tcp",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("Xvfb (Debian package xvfb)");
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let n: u32 = match line.trim().parse() {
        Ok(n) => n,
        Err(_) => {
            let _ = child.kill();
            let _ = child.wait();
            panic!("Xvfb did not say its display: {line:?}");
        }
    };
    (Xvfb(child), format!(":{n}"))
}

/// The root window as (width, height, RGB pixels), from `xwd -root`.
fn screenshot(display: &str) -> (usize, usize, Vec<[u8; 3]>) {
    let out = Command::new("xwd")
        .args(["-root", "-silent", "-display", display])
        .output()
        .expect("xwd (Debian package x11-apps)");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let d = out.stdout;
    let be = |i: usize| u32::from_be_bytes([d[4 * i], d[4 * i + 1], d[4 * i + 2], d[4 * i + 3]]);
    // XWD header (25 big-endian u32): header size, version, format, depth,
    // width, height, x offset, byte order, bitmap unit, bit order, pad, bits
    // per pixel, bytes per line, visual class, red/green/blue masks, bits per
    // rgb, colormap entries, colours, window width/height/x/y, border.
    let header = be(0) as usize;
    let (w, h) = (be(4) as usize, be(5) as usize);
    let byte_order = be(7);
    let bpp = be(11);
    let stride = be(12) as usize;
    let ncolors = be(19) as usize;
    assert_eq!(bpp, 32, "xwd bits per pixel");
    let (rm, gm, bm) = (be(14), be(15), be(16));
    let data = &d[header + 12 * ncolors..];
    let shift = |m: u32| m.trailing_zeros();
    let mut px = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let b = &data[y * stride + 4 * x..y * stride + 4 * x + 4];
            let v = if byte_order == 0 {
                u32::from_le_bytes([b[0], b[1], b[2], b[3]])
            } else {
                u32::from_be_bytes([b[0], b[1], b[2], b[3]])
            };
            px.push([
                ((v & rm) >> shift(rm)) as u8,
                ((v & gm) >> shift(gm)) as u8,
                ((v & bm) >> shift(bm)) as u8,
            ]);
        }
    }
    (w, h, px)
}

#[test]
fn the_projector_window_shows_binary_patterns_pixel_for_pixel() {
    let (sw, sh) = (160u32, 120u32);
    let (_x, display) = xvfb(sw, sh);
    let dir = TempDir::new("projector-window");
    // A 64x48 projector whose output starts at (40, 30) of the X screen.
    let mut cfg = small_rig(1, (64, 48), (16, 12));
    cfg.display.window.x = 40;
    cfg.display.window.y = 30;
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, cfg.to_toml()).unwrap();
    let p = ProjectorSize::new(64, 48);
    let patterns = [
        Pattern::Flood,
        Pattern::Dark,
        Pattern::Blocks {
            grid: BlockGrid::Quad { level: 2 },
            ids: vec![0, 3, 5, 10, 15],
        },
        Pattern::Blocks {
            grid: BlockGrid::Quad { level: 4 },
            ids: (0..256).filter(|i| (i * 7919) % 5 < 2).collect(),
        },
    ];
    let mut child = Command::new(bin("coordinator"))
        .args(["project", "--config"])
        .arg(&rig)
        .args(["--x-display", &display])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    for (k, pattern) in patterns.iter().enumerate() {
        writeln!(stdin, "{}", serde_json::to_string(pattern).unwrap()).unwrap();
        stdin.flush().unwrap();
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        assert!(line.starts_with("presented "), "pattern {k}: {line:?}");
        let mut raster = vec![0u8; p.pixels()];
        pattern.rasterize(p, &mut raster);
        let (w, h, shot) = screenshot(&display);
        assert_eq!((w, h), (sw as usize, sh as usize));
        let mut wrong = 0;
        for y in 0..sh as usize {
            for x in 0..sw as usize {
                let inside = (40..104).contains(&x) && (30..78).contains(&y);
                let want = if inside && raster[(y - 30) * 64 + (x - 40)] == 1 {
                    255
                } else {
                    0
                };
                if shot[y * w + x] != [want; 3] {
                    wrong += 1;
                }
            }
        }
        assert_eq!(
            wrong, 0,
            "pattern {k}: {wrong} pixels differ from the pattern"
        );
    }
    drop(stdin);
    assert!(child.wait().unwrap().success());
}

#[test]
fn a_capture_drives_the_projector_window_in_its_display_windows() {
    let (_x, display) = xvfb(64, 48);
    let mut cfg = small_rig(1, (32, 24), (16, 12));
    cfg.display.driver = common::config::DisplayDriver::Window;
    cfg.display.window.x_display = display;
    // Drawing takes time on this machine: the settle time covers it.
    cfg.timing.settle_us = 5_000;
    let rig = e2e::Rig::new("projector-capture", cfg);
    let mut coordinator = rig.start_coordinator();
    let mut agent = rig.start_agent("agent-0");
    let status = e2e::wait(&mut coordinator, Duration::from_secs(120));
    assert!(
        status.is_some_and(|s| s.success()),
        "{}",
        rig.log("coordinator")
    );
    assert!(e2e::wait(&mut agent, Duration::from_secs(10)).is_some());
    let timing: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(rig.timing()).unwrap()).unwrap();
    let frames = timing.as_array().unwrap();
    assert!(frames.len() > 10);
    let mut late = Vec::new();
    for f in frames {
        let start = f["display_start_ns"].as_u64().unwrap();
        let presented = f["presented_ns"]
            .as_u64()
            .unwrap_or_else(|| panic!("showing {f} was not presented"));
        // Presented after its display start was due (the window waits for it)...
        assert!(presented >= start, "{f}");
        late.push((presented - start) / 1000);
    }
    late.sort();
    println!(
        "projector window: {} showings, presentation after display start: median {} us, max {} us",
        late.len(),
        late[late.len() / 2],
        late[late.len() - 1]
    );
}

#[test]
fn a_pattern_that_does_not_fit_the_projector_is_refused_by_line() {
    let (_x, display) = xvfb(64, 48);
    let dir = TempDir::new("projector-bad-input");
    let rig = dir.path().join("rig.toml");
    std::fs::write(&rig, small_rig(1, (32, 24), (16, 12)).to_toml()).unwrap();
    let mut child = Command::new(bin("coordinator"))
        .args(["project", "--config"])
        .arg(&rig)
        .args(["--x-display", &display])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdin = child.stdin.take().unwrap();
    // A 32x24 projector's quad level 2 has 16 blocks.
    writeln!(stdin, "flood").unwrap();
    writeln!(
        stdin,
        r#"{{"blocks":{{"grid":{{"quad":{{"level":2}}}},"ids":[3,99]}}}}"#
    )
    .unwrap();
    drop(stdin);
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("stdin line 2: block 99 of a grid of 16 blocks"),
        "{err}"
    );
}
