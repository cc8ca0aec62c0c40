//! The display window's slack: spare time after a frame's bracket for the
//! cameras' trigger latency. Too little and agents miss windows (a showing
//! that some agent missed is shown again, one whole window, for every agent
//! that missed it); too much and every frame pays for it. The coordinator
//! measures each showing's overrun (how much later than planned its latest
//! camera ended, over every agent) and picks the slack that minimises the
//! expected time a showing costs: the slack itself plus the chance that the
//! showing's overrun exceeds it times a retake. Taking the latest agent of
//! each showing, rather than every agent's report alone, measures what a
//! host's stall does: it makes many agents late in the same window, which
//! costs one retake, not one per agent.

use std::collections::VecDeque;

/// Showings' overruns kept: about 130 frames' worth of 16 agents' reports
/// before, now one sample per showing.
const SAMPLES: usize = 1024;
/// Showings between two choices of the slack.
const EVERY: u64 = 16;
/// Showings before the first choice (until then, the configured slack).
const FIRST: u64 = 8;
/// Showings after a miss before the slack is chosen again: the widening a
/// miss makes lasts that long (a stall is usually over by then; kept for the
/// next 16 showings, one 16 ms stall cost 0.3 s of slack in a 4 s capture).
const AFTER_MISS: u64 = 2;
/// The most slack a window gets.
pub const MAX_SLACK_US: u64 = 50_000;

pub struct Slack {
    slack_us: u64,
    min_us: u64,
    /// The least a retake costs, whatever its window: its schedule's lead.
    retake_lead_us: u64,
    overruns_us: VecDeque<u64>,
    /// Showings until the next choice.
    until_choice: u64,
}

impl Slack {
    /// Starts at `initial_us` (the rig config's `slack_us`) and never goes
    /// below `min_us`. A retake costs its window, and at least
    /// `retake_lead_us`: a retake is scheduled that far ahead, and where
    /// windows are shorter (instant exposures, whose window is only the
    /// slack) the frames behind it wait for it. Priced at the window alone, a
    /// miss there cost less than any slack above the floor, which then stayed
    /// at the floor however often windows were missed: at a 50 us floor the
    /// demo's brute force retook 176 of its 768 frames and failed on one
    /// missed 6 times.
    pub fn new(initial_us: u64, min_us: u64, retake_lead_us: u64) -> Slack {
        Slack {
            slack_us: initial_us.clamp(min_us, MAX_SLACK_US.max(min_us)),
            min_us,
            retake_lead_us,
            overruns_us: VecDeque::with_capacity(SAMPLES),
            until_choice: FIRST,
        }
    }

    fn max_us(&self) -> u64 {
        MAX_SLACK_US.max(self.min_us)
    }

    pub fn current_us(&self) -> u64 {
        self.slack_us
    }

    /// An agent missed a window, its cameras `overrun_us` late: the slack
    /// widens at once (misses come in bursts: a host that stalls), only as
    /// far as that overrun and a quarter (widening by a factor per miss
    /// ratchets the slack up through a burst), and is chosen again
    /// [`AFTER_MISS`] showings later, which weighs the burst against the rest.
    pub fn missed(&mut self, overrun_us: u64) {
        self.slack_us = self
            .slack_us
            .max(covering(overrun_us))
            .clamp(self.min_us, self.max_us());
        self.until_choice = self.until_choice.min(AFTER_MISS);
    }

    /// A showing every agent has reported: the latest of its agents' overruns
    /// against the bracket's planned end (microseconds), and how long its
    /// window is.
    pub fn showing(&mut self, overrun_us: u64, window_us: u64) {
        if self.overruns_us.len() == SAMPLES {
            self.overruns_us.pop_front();
        }
        self.overruns_us.push_back(overrun_us);
        self.untaught_showing(window_us);
    }

    /// A showing whose overrun says nothing of the trigger latency (one
    /// scheduled after a pause, a retake: the session's `teaches_slack`):
    /// it counts towards the next choice but its overrun is not kept. After
    /// a pause (a level's transition, a calibration step) the agents are
    /// busy with what the pause was for, and a schedule reaches them late
    /// for that reason; slack on every window would pay for it in every
    /// frame, where a retake of the few it makes late pays once.
    pub fn untaught_showing(&mut self, window_us: u64) {
        self.until_choice -= 1;
        if self.until_choice == 0 {
            self.until_choice = EVERY;
            self.slack_us = self.best(window_us.max(self.retake_lead_us));
        }
    }

    /// The slack `s` that minimises `s + P(overrun > s) * retake`, P from the
    /// kept showings with one unseen overrun beyond every slack (so the
    /// largest one seen is not taken for a sure thing).
    fn best(&self, retake_us: u64) -> u64 {
        let mut v: Vec<u64> = self.overruns_us.iter().copied().collect();
        v.sort_unstable();
        let n = v.len() as f64;
        let retake = retake_us as f64;
        let max = self.max_us();
        let mut best = (f64::INFINITY, max);
        // Candidates: the floor and every overrun seen (k of them are no larger).
        let candidates = std::iter::once((self.min_us, v.partition_point(|&o| o <= self.min_us)))
            .chain(v.iter().enumerate().map(|(i, &o)| (o, i + 1)));
        for (s, within) in candidates {
            let s = s.clamp(self.min_us, max);
            let beyond = (v.len() - within) as f64 + 1.0;
            let cost = s as f64 + retake * beyond / (n + 1.0);
            if cost < best.0 {
                best = (cost, s);
            }
        }
        best.1
    }
}

/// The least slack of a frame's showing again after its `misses`-th miss,
/// when the showing it missed overran by `overrun_us`: that overrun and a
/// quarter, doubled for every miss after the first (at most
/// [`MAX_SLACK_US`]). The slack chosen for every frame may rightly prefer a
/// retake now and then to more slack on all of them; but a host that keeps
/// waking late for one frame's windows would miss it until the capture
/// fails (at `max_retakes`), each retake as short of room as the last.
/// Seen on the fake-GigE cameras in a stalling stretch of CI: a frame
/// missed 26 times, by 0.1-4 ms each time, its retakes given 1.25 times the
/// miss before.
pub fn retake_slack_us(overrun_us: u64, misses: u32) -> u64 {
    covering(overrun_us)
        .saturating_mul(1 << misses.saturating_sub(1).min(16))
        .min(MAX_SLACK_US)
}

/// The slack a miss by `overrun_us` asks for: that overrun and a quarter.
fn covering(overrun_us: u64) -> u64 {
    overrun_us.saturating_add(overrun_us / 4)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_missed_again_gets_more_room_each_time() {
        assert_eq!(retake_slack_us(1000, 1), 1250);
        assert_eq!(retake_slack_us(1000, 2), 2500);
        assert_eq!(retake_slack_us(1000, 4), 10_000);
        assert_eq!(retake_slack_us(1000, 10), MAX_SLACK_US);
        assert_eq!(retake_slack_us(u64::MAX / 2, 40), MAX_SLACK_US);
        // A miss that did not overrun (a lost frame) asks for nothing more.
        assert_eq!(retake_slack_us(0, 3), 0);
    }

    #[test]
    fn keeps_the_configured_slack_until_it_has_measured_enough() {
        let mut s = Slack::new(2000, 200, 0);
        for _ in 0..FIRST - 1 {
            s.showing(10, 12_500);
        }
        assert_eq!(s.current_us(), 2000);
        s.showing(10, 12_500);
        assert_eq!(s.current_us(), 200);
    }

    #[test]
    fn narrows_to_what_the_overruns_need_and_no_lower_than_the_floor() {
        // Every showing overruns by 300 us: a slack of 300 misses nothing;
        // below it every frame would be retaken.
        let mut s = Slack::new(2000, 200, 0);
        for _ in 0..EVERY * 2 {
            s.showing(300, 12_500);
        }
        assert_eq!(s.current_us(), 300);
        let mut s = Slack::new(2000, 500, 0);
        for _ in 0..EVERY * 2 {
            s.showing(300, 12_500);
        }
        assert_eq!(s.current_us(), 500);
    }

    #[test]
    fn weighs_a_late_showing_against_what_covering_it_costs() {
        // 1 showing in `every` overruns by 5 ms, the rest by 100 us. A retake
        // (12.5 ms) 1 time in 128 costs ~0.1 ms a frame, cheaper than 5 ms of
        // slack on every frame; 1 time in 2 (as when each of 100 agents is
        // late 1 time in 128, independently: the latest of them is late in
        // 54% of showings) it costs ~6 ms, and 5 ms of slack is cheaper.
        let feed = |every| {
            let mut s = Slack::new(2000, 50, 0);
            for i in 0..SAMPLES as u64 {
                let late = if i % every == every - 1 { 5000 } else { 100 };
                s.showing(late, 12_500);
            }
            s.current_us()
        };
        assert_eq!(feed(128), 100);
        assert_eq!(feed(2), 5000);
    }

    #[test]
    fn untaught_showings_count_but_teach_nothing() {
        // The same late showings, once in the stream and once after pauses.
        let run = |untaught: bool| {
            let mut s = Slack::new(2000, 50, 10_000);
            for i in 0..64 {
                let late = if i % 2 == 0 { 3000 } else { 0 };
                match untaught && i % 2 == 0 {
                    true => s.untaught_showing(12_500),
                    false => s.showing(late, 12_500),
                }
            }
            s.current_us()
        };
        // Every other showing 3 ms late: covering them (3 ms a frame) is
        // cheaper than a retake (12.5 ms) every other frame.
        assert_eq!(run(false), 3000);
        // After pauses, they are retaken instead; and the first choice
        // still comes after FIRST showings, away from the configured 2 ms.
        assert_eq!(run(true), 50);
        let mut s = Slack::new(2000, 50, 10_000);
        for _ in 0..FIRST {
            s.untaught_showing(12_500);
        }
        assert_eq!(s.current_us(), 50);
    }

    #[test]
    fn a_miss_widens_the_slack_at_once_for_a_few_showings_then_the_burst_is_weighed() {
        let burst = |late: usize| {
            let mut s = Slack::new(1000, 200, 0);
            for _ in 0..FIRST {
                s.showing(100, 12_500);
            }
            assert_eq!(s.current_us(), 200);
            s.missed(3000);
            assert_eq!(s.current_us(), 3750, "past the overrun, a quarter to spare");
            s.missed(100);
            assert_eq!(s.current_us(), 3750, "a smaller miss does not widen it");
            s.missed(100_000);
            assert_eq!(s.current_us(), MAX_SLACK_US);
            // Chosen again two showings later, from every showing kept: 8 of
            // 100 us, then the burst's. A retake costs 12.5 ms x (showings
            // beyond the slack + 1) / (showings + 1).
            for i in 0..AFTER_MISS as usize {
                assert_eq!(s.current_us(), MAX_SLACK_US, "widened until then");
                s.showing(if i < late { 3000 } else { 100 }, 12_500);
            }
            s.current_us()
        };
        // Neither late: 0.2 + 1.1 ms against nothing better. Both 3 ms late:
        // 0.2 + 3.4 ms against 3 + 1.1 ms, still cheaper to retake; a
        // burst that goes on is weighed again after its next miss.
        assert_eq!(burst(0), 200);
        assert_eq!(burst(2), 200);
        // Past a few late showings in the sample, covering them pays.
        let mut s = Slack::new(1000, 200, 0);
        for i in 0..FIRST + EVERY {
            s.showing(if i % 3 == 0 { 3000 } else { 100 }, 12_500);
        }
        assert_eq!(s.current_us(), 3000);
    }

    #[test]
    fn a_retake_costs_at_least_its_lead_where_windows_are_shorter() {
        // Windows of 250 us (instant exposures: the slack alone), and one
        // showing in 8 overruns by 400 us. Priced at the window, covering
        // it (400 us a showing) costs more than retaking 1 in 8 (~31 us);
        // priced at a 10 ms lead, the retakes cost ~1.3 ms a showing.
        let feed = |lead| {
            let mut s = Slack::new(2000, 50, lead);
            for i in 0..(FIRST + 4 * EVERY) {
                s.showing(if i % 8 == 0 { 400 } else { 100 }, 250);
            }
            s.current_us()
        };
        assert_eq!(feed(0), 100);
        assert_eq!(feed(10_000), 400);
    }
}
