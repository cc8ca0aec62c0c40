//! Capture progress: on a terminal, one line redrawn in place (the level, a bar
//! of frames done, time left, blocks lit, entries stored, each agent's health);
//! otherwise (a log file, systemd's journal) the same line as a log record every
//! few seconds.

use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};
use tracing::info;

pub struct Progress {
    tty: bool,
    /// Redraw at most this often.
    every: Duration,
    last: Option<Instant>,
    label: String,
    total: usize,
    done: usize,
    blocks: usize,
    start: Instant,
}

impl Default for Progress {
    fn default() -> Self {
        let tty = std::io::stderr().is_terminal();
        Progress {
            tty,
            every: Duration::from_millis(if tty { 100 } else { 5000 }),
            last: None,
            label: String::new(),
            total: 0,
            done: 0,
            blocks: 0,
            start: Instant::now(),
        }
    }
}

impl Progress {
    /// A new stage: `total` frames (0 if unknown) lighting `blocks` blocks.
    pub fn begin(&mut self, label: String, total: usize, blocks: usize) {
        self.finish_line();
        self.label = label;
        self.total = total;
        self.done = 0;
        self.blocks = blocks;
        self.start = Instant::now();
        self.last = None;
    }

    /// One more frame of the stage is done; `agents` describes the agents'
    /// health, asked for only when the line is drawn.
    pub fn frame_done(&mut self, entries_stored: u64, agents: impl FnOnce() -> String) {
        self.done += 1;
        let due = self.last.is_none_or(|t| t.elapsed() >= self.every);
        if due || self.done == self.total {
            self.last = Some(Instant::now());
            let line = self.line(entries_stored, &agents());
            if self.tty {
                let mut e = std::io::stderr().lock();
                let _ = write!(e, "\r\x1b[K{line}");
                let _ = e.flush();
            } else {
                info!(target: "progress", "{line}");
            }
        }
    }

    /// Ends the redrawn line (before other output).
    pub fn finish_line(&mut self) {
        if self.tty && self.last.is_some() {
            eprintln!();
            self.last = None;
        }
    }

    fn line(&self, entries: u64, agents: &str) -> String {
        let elapsed = self.start.elapsed().as_secs_f64();
        let width = 24;
        let (bar, left) = if let Some(full) = (self.done * width).checked_div(self.total) {
            let left = elapsed / self.done as f64 * (self.total - self.done) as f64;
            (
                format!(
                    "[{}{}] {}/{} frames",
                    "#".repeat(full),
                    ".".repeat(width - full),
                    self.done,
                    self.total
                ),
                format!("{} left", clock(left)),
            )
        } else {
            (
                format!("{} frames", self.done),
                format!("{} in", clock(elapsed)),
            )
        };
        format!(
            "{:<12} {bar}  {left}  {} blocks lit  {} entries stored  agents: {agents}",
            self.label,
            self.blocks,
            si(entries)
        )
    }
}

fn clock(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    format!("{}:{:02}", s / 60, s % 60)
}

fn si(n: u64) -> String {
    match n {
        0..=9_999 => n.to_string(),
        10_000..=9_999_999 => format!("{:.1}k", n as f64 / 1e3),
        _ => format!("{:.2}M", n as f64 / 1e6),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_counts_frames_and_estimates_time_left() {
        let mut p = Progress::default();
        p.begin("level 2".into(), 8, 1234);
        p.done = 2;
        p.start = Instant::now() - Duration::from_secs(10);
        let l = p.line(12_345_678, "a ok, b away 3 s");
        assert!(l.starts_with("level 2      [######..................] 2/8 frames  0:30 left  1234 blocks lit  12.35M entries stored"), "{l}");
        assert!(l.ends_with("agents: a ok, b away 3 s"), "{l}");
        p.begin("calibration".into(), 0, 1);
        p.done = 3;
        assert!(
            p.line(0, "").contains("3 frames  0:00 in"),
            "{}",
            p.line(0, "")
        );
    }
}
