//! Camera drivers. Each camera runs on an OS thread of its own behind a channel
//! (vendor SDKs block), takes one exposure command at a time, exposes its
//! bracket inside the frame's display window and reports when, on the
//! coordinator's clock. Drivers never process pixels beyond reading them out.

use common::config::SimTrigger;
use common::net::now_ns;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};

/// One bracket to expose.
#[derive(Clone, Debug)]
pub struct ExposeCommand {
    pub exposures_us: Vec<u32>,
    /// Coordinator clock.
    pub display_start_ns: u64,
    pub settle_us: u64,
    pub readout_us: u64,
    pub gain: f32,
    /// When the command reached the camera (coordinator clock): a camera
    /// armed ahead ([`SimTrigger::Scheduled`]) cannot start before it.
    pub armed_ns: u64,
    /// The end of the frame's display window (coordinator clock). A bracket
    /// that cannot end by then is not exposed (see [`Exposed::not_exposed`]).
    pub window_end_ns: u64,
}

impl ExposeCommand {
    /// When the bracket is triggered: the window's start and its settling.
    pub fn trigger_ns(&self) -> u64 {
        self.display_start_ns + self.settle_us * 1000
    }
}

/// What a camera captured.
pub enum Pixels {
    /// A simulated camera: the frames are rendered, in frame order, by the
    /// processing stage from the simulated scene (what the sensor integrated
    /// during the reported interval).
    Simulated,
    /// A device's frames, one per bracket entry, in the rig sensor's digital
    /// numbers (RGB; a mono camera repeats its value).
    Raw(Vec<common::hdr::RawFrame>),
}

pub struct Exposed {
    /// Start of the first exposure and end of the last, coordinator clock.
    pub start_ns: u64,
    pub end_ns: u64,
    pub pixels: Pixels,
    /// The bracket could not be captured whole (a frame lost or incomplete,
    /// the camera gone): nothing of it is used, the frame is taken again.
    pub lost: Option<String>,
    /// The bracket was not exposed: it could not have ended inside its
    /// window (see [`Exposed::not_exposed`]); the frame is taken again.
    pub not_exposed: Option<String>,
    /// The camera's own timestamp of each frame (its clock), when it has one.
    pub device_timestamps_ns: Vec<u64>,
    /// The camera went away (false) or came back (true) during this command.
    pub status: Vec<(bool, String)>,
}

impl Exposed {
    pub fn new(start_ns: u64, end_ns: u64, pixels: Pixels) -> Exposed {
        Exposed {
            start_ns,
            end_ns,
            pixels,
            lost: None,
            not_exposed: None,
            device_timestamps_ns: Vec::new(),
            status: Vec::new(),
        }
    }

    /// A bracket that could start no earlier than `start_ns` and then takes
    /// at least `span_ns` cannot end inside its window: it is not exposed,
    /// and reported with the times it would have taken (which the
    /// coordinator's slack learns from). Exposed anyway, it would only hold
    /// the camera into the next window and make that frame late too: a
    /// level's first schedule that came late cost two retakes, not one.
    pub fn not_exposed(cmd: &ExposeCommand, start_ns: u64, span_ns: u64) -> Option<Exposed> {
        let end_ns = start_ns + span_ns;
        if end_ns <= cmd.window_end_ns {
            return None;
        }
        let mut e = Exposed::new(start_ns, end_ns, Pixels::Raw(Vec::new()));
        e.not_exposed = Some(format!(
            "it could start only {} us into its window and end {} us after it",
            start_ns.saturating_sub(cmd.display_start_ns) / 1000,
            (end_ns - cmd.window_end_ns) / 1000
        ));
        Some(e)
    }
}

/// A camera driver (runs on its own thread).
pub trait CameraDriver: Send + 'static {
    fn expose(&mut self, cmd: &ExposeCommand, clock: &Clock) -> Result<Exposed, String>;
}

/// This host's estimate of the coordinator's clock.
#[derive(Clone)]
pub struct Clock {
    offset_ns: Arc<AtomicI64>,
    best_rtt_ns: Arc<AtomicU64>,
}

impl Default for Clock {
    fn default() -> Self {
        Clock {
            offset_ns: Arc::new(AtomicI64::new(0)),
            best_rtt_ns: Arc::new(AtomicU64::new(u64::MAX)),
        }
    }
}

impl Clock {
    /// Coordinator time now.
    pub fn now(&self) -> u64 {
        (now_ns() as i64 + self.offset_ns.load(Ordering::Relaxed)) as u64
    }
    /// A clock sample: keeps the offset of the lowest round trip seen (it
    /// has the least queueing in it).
    pub fn offer(&self, rtt_ns: u64, offset_ns: i64) {
        if rtt_ns <= self.best_rtt_ns.load(Ordering::Relaxed) {
            self.best_rtt_ns.store(rtt_ns, Ordering::Relaxed);
            self.offset_ns.store(offset_ns, Ordering::Relaxed);
            tracing::debug!(
                rtt_us = rtt_ns / 1000,
                offset_us = offset_ns / 1000,
                "clock offset"
            );
        }
    }
    /// The coordinator's answer to a ping sent at `agent_sent_ns` (this
    /// host's clock), stamped `coordinator_ns`: offers the sample, taking the
    /// coordinator's stamp as the middle of the round trip.
    pub fn pong(&self, agent_sent_ns: u64, coordinator_ns: u64) {
        let back = now_ns();
        self.offer(
            back.saturating_sub(agent_sent_ns),
            coordinator_ns as i64 - ((agent_sent_ns + back) / 2) as i64,
        );
    }

    /// Sleeps until coordinator time `t_ns`.
    pub fn sleep_until(&self, t_ns: u64) {
        let now = self.now();
        if t_ns > now {
            std::thread::sleep(Duration::from_nanos(t_ns - now));
        }
    }
}

/// The driver of a camera of this agent's config.
/// `sensor_bits`: the rig sensor's depth, which device frames are scaled to.
#[cfg_attr(not(feature = "aravis"), allow(unused_variables))]
pub fn driver_for(
    c: &common::config::AgentCamera,
    sensor_bits: u8,
    simulate_exposure_time: bool,
    trigger: SimTrigger,
) -> Result<Box<dyn CameraDriver>, String> {
    match c.driver.as_str() {
        "sim" => Ok(Box::new(SimShutter::new(simulate_exposure_time, trigger))),
        #[cfg(feature = "aravis")]
        "aravis" => Ok(Box::new(crate::gige::AravisCamera::new(c, sensor_bits)?)),
        other => Err(format!(
            "driver '{other}' is not built into this node-agent (build with --features aravis)"
        )),
    }
}

/// The simulated camera's shutter: waits for the display window and, when the
/// rig says so, takes the exposure and readout time for real.
pub struct SimShutter {
    real_time: bool,
    trigger: SimTrigger,
    /// Scheduled triggers: when the sensor's last bracket ends.
    free_ns: u64,
}

impl SimShutter {
    pub fn new(real_time: bool, trigger: SimTrigger) -> SimShutter {
        SimShutter {
            real_time,
            trigger,
            free_ns: 0,
        }
    }
}

impl CameraDriver for SimShutter {
    fn expose(&mut self, cmd: &ExposeCommand, clock: &Clock) -> Result<Exposed, String> {
        let trigger_ns = cmd.trigger_ns();
        let start_ns = match self.trigger {
            // This thread wakes for the display window (late if the OS is
            // slow to schedule it) and starts the bracket.
            SimTrigger::Software => {
                clock.sleep_until(trigger_ns);
                clock.now()
            }
            // The sensor was armed when the command came and starts on its
            // own clock, once its previous bracket is over.
            SimTrigger::Scheduled => trigger_ns.max(cmd.armed_ns).max(self.free_ns),
        };
        // The sensor times the bracket itself (a hardware-timed sequence), so
        // the exposures end when the bracket's time has passed since the
        // trigger, however late this thread comes back for the frames.
        let bracket_ns: u64 = cmd
            .exposures_us
            .iter()
            .map(|&e| (e as u64 + cmd.readout_us) * 1000)
            .sum();
        let span_ns = if self.real_time { bracket_ns } else { 0 };
        // (The sensor stays free for the next window.)
        if let Some(e) = Exposed::not_exposed(cmd, start_ns, span_ns) {
            return Ok(e);
        }
        let end_ns = start_ns + span_ns;
        self.free_ns = end_ns;
        clock.sleep_until(end_ns);
        Ok(Exposed::new(start_ns, end_ns, Pixels::Simulated))
    }
}

type Job = (ExposeCommand, oneshot::Sender<Result<Exposed, String>>);

/// A camera thread and its command channel.
pub struct CameraThread {
    tx: mpsc::UnboundedSender<Job>,
}

impl CameraThread {
    pub fn spawn(name: String, mut driver: Box<dyn CameraDriver>, clock: Clock) -> Self {
        let (tx, mut rx) = mpsc::unbounded_channel::<Job>();
        std::thread::Builder::new()
            .name(format!("camera-{name}"))
            .spawn(move || {
                trigger_priority(&name);
                while let Some((cmd, reply)) = rx.blocking_recv() {
                    let _ = reply.send(driver.expose(&cmd, &clock));
                }
            })
            .expect("spawn camera thread");
        CameraThread { tx }
    }

    /// Starts exposing one bracket; the receiver resolves when the camera is done.
    pub fn submit(&self, cmd: ExposeCommand) -> oneshot::Receiver<Result<Exposed, String>> {
        let (reply, rx) = oneshot::channel();
        // A stopped thread drops `reply`, which the receiver reports.
        let _ = self.tx.send((cmd, reply));
        rx
    }
}

/// Gives the calling camera thread what a software trigger needs to wake on
/// time: real-time (FIFO) scheduling, so that it runs as soon as its timer
/// fires rather than after whatever else this host is computing, and a timer
/// slack of 1 us instead of Linux's default 50 us. The thread only waits and
/// hands frames on, so it cannot starve the processing threads. Without the
/// privilege (`CAP_SYS_NICE`, or root) it keeps normal scheduling, and says so.
#[cfg(target_os = "linux")]
fn trigger_priority(camera: &str) {
    // SAFETY: plain system calls on the calling thread with valid arguments.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
        let param = libc::sched_param { sched_priority: 10 };
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) != 0 {
            tracing::info!(
                camera,
                "camera thread at normal priority ({}): triggers may wake late on a busy host",
                std::io::Error::last_os_error()
            );
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn trigger_priority(_camera: &str) {}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bracket for the window starting at `display_start_ns`, which reached
    /// the camera at `armed_ns`: 100 us of settling, 50 us of readout.
    fn command(display_start_ns: u64, armed_ns: u64, exposures_us: Vec<u32>) -> ExposeCommand {
        ExposeCommand {
            exposures_us,
            display_start_ns,
            settle_us: 100,
            readout_us: 50,
            gain: 1.0,
            armed_ns,
            // No window to fit unless a test gives one.
            window_end_ns: u64::MAX,
        }
    }

    #[test]
    fn a_scheduled_trigger_starts_at_the_window_however_late_the_thread_comes() {
        let clock = Clock::default();
        let mut shutter = SimShutter::new(true, SimTrigger::Scheduled);
        // Armed ahead: the bracket starts at the window's start and its
        // settling, to the nanosecond, and takes its time for real.
        let t0 = clock.now() + 2_000_000;
        // The next window, armed too, starts before this bracket is over.
        let next = command(t0 + 1_000_000, clock.now(), vec![500]);
        let e = shutter
            .expose(&command(t0, clock.now(), vec![1000, 2000]), &clock)
            .unwrap();
        assert_eq!(e.start_ns, t0 + 100_000);
        assert_eq!(e.end_ns, e.start_ns + (1000 + 50 + 2000 + 50) * 1000);
        assert!(clock.now() >= e.end_ns);
        // It starts when the sensor is done.
        let e2 = shutter.expose(&next, &clock).unwrap();
        assert_eq!(e2.start_ns, e.end_ns);
        assert_eq!(e2.end_ns, e2.start_ns + 550_000);
        // Armed 2 ms ago for a window that started 0.9 ms ago (the sensor idle
        // since 2 ms before), and this thread only gets to it now: the
        // sensor started on time all the same.
        std::thread::sleep(Duration::from_millis(3));
        let now = clock.now();
        let late_thread = command(now - 1_000_000, now - 2_000_000, vec![500]);
        let e3 = shutter.expose(&late_thread, &clock).unwrap();
        assert_eq!(e3.start_ns, now - 900_000);
        // A command that reached the camera after its window's start can only
        // start when it came.
        let now = clock.now();
        let e4 = shutter
            .expose(&command(now - 1_000_000, now, vec![500]), &clock)
            .unwrap();
        assert_eq!(e4.start_ns, now);
    }

    /// A schedule that reached the camera after its window had started, by
    /// more than the window's spare time: the bracket is not exposed, and the
    /// next window's bracket starts on time. (Exposed, it would have ended
    /// 0.8 ms into the next window and started that bracket 0.7 ms late.)
    #[test]
    fn a_bracket_that_cannot_end_in_its_window_is_not_exposed_and_holds_up_nothing() {
        let clock = Clock::default();
        let mut shutter = SimShutter::new(true, SimTrigger::Scheduled);
        // Windows of 100 us settling, 550 us of bracket and 100 us of slack.
        let window = |start: u64, armed: u64| {
            let mut c = command(start, armed, vec![500]);
            c.window_end_ns = start + 750_000;
            c
        };
        let t0 = clock.now() + 5_000_000;
        // Armed 1 ms into its window: it would end 0.8 ms after it.
        let late = window(t0, t0 + 1_000_000);
        let e = shutter.expose(&late, &clock).unwrap();
        let why = e.not_exposed.as_deref().expect("not exposed");
        assert!(
            why.contains("1000 us into its window and end 800 us after"),
            "{why}"
        );
        assert!(e.lost.is_none());
        assert_eq!(
            (e.start_ns, e.end_ns),
            (t0 + 1_000_000, t0 + 1_550_000),
            "as it would have been"
        );
        assert!(
            clock.now() < t0,
            "it did not wait for a bracket it did not take"
        );
        // The next window, armed in time, starts at its trigger: nothing
        // held the sensor (the bracket above, exposed, would have until
        // 0.7 ms past it).
        let t1 = t0 + 750_000;
        let e = shutter.expose(&window(t1, clock.now()), &clock).unwrap();
        assert!(e.not_exposed.is_none());
        assert_eq!(e.start_ns, t1 + 100_000);
        // One that just fits (armed 200 us in: its settling and all of the
        // slack) is exposed, late, and ends with its window.
        let t2 = t1 + 750_000;
        let tight = window(t2, t2 + 200_000);
        let e = shutter.expose(&tight, &clock).unwrap();
        assert!(e.not_exposed.is_none());
        assert_eq!(e.start_ns, t2 + 200_000);
        assert_eq!(e.end_ns, tight.window_end_ns);
        // A software trigger whose thread wakes too late does not expose either.
        let mut shutter = SimShutter::new(true, SimTrigger::Software);
        let now = clock.now();
        let e = shutter
            .expose(&window(now - 1_000_000, now - 2_000_000), &clock)
            .unwrap();
        assert!(e.not_exposed.is_some() && e.lost.is_none());
        assert!(e.start_ns >= now);
    }

    #[test]
    fn a_software_trigger_starts_when_the_thread_wakes() {
        let clock = Clock::default();
        let mut shutter = SimShutter::new(true, SimTrigger::Software);
        // The same late thread as above: this trigger fires only now.
        let now = clock.now();
        let e = shutter
            .expose(
                &command(now - 1_000_000, now - 2_000_000, vec![500]),
                &clock,
            )
            .unwrap();
        assert!(e.start_ns >= now, "{} < {now}", e.start_ns);
        assert_eq!(e.end_ns - e.start_ns, 550_000);
        // One ahead starts at its window, late by this host's wake-up only.
        let t0 = clock.now() + 1_000_000;
        let e = shutter
            .expose(&command(t0, clock.now(), vec![500]), &clock)
            .unwrap();
        assert!(e.start_ns >= t0 + 100_000);
    }
}
