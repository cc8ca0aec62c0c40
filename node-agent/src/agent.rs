//! The agent's network side: connect to the coordinator (with backoff), join,
//! keep the clock offset, and run a capture session: the control stream in,
//! the camera stage (exposes every frame inside its display window), the
//! processing stage (a thread, see [`crate::process`]) and the streams out.

use crate::camera::{CameraThread, Clock, ExposeCommand, Exposed};
use crate::process::{Outgoing, Processor, Work};
use anyhow::{anyhow, Context, Result};
use common::acquisition::LevelPlan;
use common::config::{AgentConfig, RigConfig};
use common::net::{self, Liveness};
use common::wire::{
    close, AgentMessage, CameraExposure, CameraInfo, ColumnHeader, CoordinatorMessage, FrameDone,
    FrameKind, FrameSchedule, Join, MAX_CONTROL_MESSAGE, PROTOCOL_VERSION,
};
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, oneshot};
use tracing::{debug, info, warn};

/// How a session ended badly.
#[derive(Debug)]
enum SessionError {
    /// The coordinator is not there (yet): try again.
    Unreachable(String),
    /// The coordinator refused this agent: trying again will not help.
    Refused(String),
    /// The connection broke after the join.
    Lost(String),
}

/// A projector host's side of a capture: what it does with the schedule.
pub trait ProjectorSink: Send + Sync + 'static {
    /// A capture starts with this rig.
    fn welcome(&self, rig: &RigConfig) -> Result<(), String>;
    /// A `Level`, a `Frame` (every showing) or the end of the capture.
    fn message(&self, m: &CoordinatorMessage);
    /// The host's estimate of the coordinator's clock.
    fn clock(&self) -> &Clock;
}

/// What this process is to the coordinator.
#[derive(Clone)]
pub enum Role {
    /// A node agent driving the cameras of its config.
    Agent,
    /// A projector host (`display.watchers`): shows the schedule, sends nothing
    /// but clock pings.
    Projector(Arc<dyn ProjectorSink>),
}

/// Runs the agent: connects, serves captures; with `once`, exits after one.
pub async fn run(cfg: AgentConfig, once: bool) -> Result<()> {
    run_as(cfg, once, Role::Agent).await
}

/// [`run`] in a given role.
pub async fn run_as(cfg: AgentConfig, once: bool, role: Role) -> Result<()> {
    let liveness = Liveness::default();
    let client = net::client_config(&cfg.ca, &cfg.cert, &cfg.key, liveness)?;
    let addr: SocketAddr = cfg.coordinator.parse()?;
    let bind: SocketAddr = if addr.is_ipv4() {
        "0.0.0.0:0".parse()?
    } else {
        "[::]:0".parse()?
    };
    let mut endpoint = net::endpoint(bind, None).context("opening a UDP socket")?;
    endpoint.set_default_client_config(client);
    let first = Duration::from_millis(100);
    let mut backoff = first;
    let max = Duration::from_secs_f64(cfg.max_backoff_s);
    loop {
        match session(&endpoint, addr, &cfg, &role).await {
            Ok(()) => {
                info!("capture finished");
                if once {
                    endpoint.wait_idle().await;
                    return Ok(());
                }
                backoff = first;
            }
            Err(SessionError::Refused(r)) => {
                return Err(anyhow!(
                    "the coordinator at {addr} refused agent {}: {r}",
                    cfg.name
                ))
            }
            Err(SessionError::Unreachable(e)) => {
                info!("coordinator {addr} not reachable ({e}); retrying in {backoff:?}");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(max);
            }
            Err(SessionError::Lost(e)) => {
                if once {
                    return Err(anyhow!("connection to the coordinator lost: {e}"));
                }
                warn!("connection to the coordinator lost: {e}; reconnecting");
                tokio::time::sleep(backoff).await;
            }
        }
    }
}

/// A TLS alert from the peer (a refused certificate) is final; anything else
/// before the join may be a coordinator that is not up yet.
fn classify(e: quinn::ConnectionError) -> SessionError {
    use quinn::ConnectionError as C;
    match &e {
        C::ConnectionClosed(c) if (0x100..0x200).contains(&u64::from(c.error_code)) => {
            SessionError::Refused(format!("TLS handshake refused: {e}"))
        }
        C::TransportError(t) if (0x100..0x200).contains(&u64::from(t.code)) => {
            SessionError::Refused(format!("TLS handshake failed: {e}"))
        }
        // A coordinator shutting down (a capture just ended) or busy with a
        // capture without this agent: try again.
        C::ApplicationClosed(a)
            if [close::DONE, close::BUSY]
                .map(u64::from)
                .contains(&u64::from(a.error_code)) =>
        {
            SessionError::Unreachable(String::from_utf8_lossy(&a.reason).into_owned())
        }
        C::ApplicationClosed(a) => {
            SessionError::Refused(String::from_utf8_lossy(&a.reason).into_owned())
        }
        _ => SessionError::Unreachable(e.to_string()),
    }
}

async fn session(
    endpoint: &quinn::Endpoint,
    addr: SocketAddr,
    cfg: &AgentConfig,
    role: &Role,
) -> Result<(), SessionError> {
    let conn = endpoint
        .connect(addr, &cfg.server_name)
        .map_err(|e| SessionError::Unreachable(e.to_string()))?
        .await
        .map_err(classify)?;
    let (mut send, mut recv) = conn.open_bi().await.map_err(classify)?;
    let join = Join {
        protocol_version: PROTOCOL_VERSION,
        agent: cfg.name.clone(),
        software: common::VERSION.into(),
        cameras: cfg
            .cameras
            .iter()
            .map(|c| CameraInfo {
                name: c.name.clone(),
                width: c.width,
                height: c.height,
                driver: c.driver.clone(),
            })
            .collect(),
    };
    let first = match role {
        Role::Agent => AgentMessage::Join(join),
        Role::Projector(_) => AgentMessage::WatchProjector {
            protocol_version: PROTOCOL_VERSION,
            name: cfg.name.clone(),
            software: common::VERSION.into(),
        },
    };
    net::write_message(&mut send, &first)
        .await
        .map_err(|e| SessionError::Unreachable(e.to_string()))?;
    // The join is complete only when the coordinator answers: a refused client
    // certificate shows here, not at connect.
    let first =
        net::read_message::<CoordinatorMessage>(&mut recv, "welcome", MAX_CONTROL_MESSAGE).await;
    let welcome = match first {
        Ok(Some(CoordinatorMessage::Welcome(w))) => w,
        Ok(Some(CoordinatorMessage::Reject { reason })) => {
            return Err(SessionError::Refused(reason))
        }
        Ok(other) => {
            return Err(SessionError::Lost(format!(
                "expected a welcome, got {other:?}"
            )))
        }
        Err(e) => {
            return Err(match conn.close_reason() {
                Some(r) => classify(r),
                None => SessionError::Unreachable(e.to_string()),
            })
        }
    };
    if welcome.protocol_version != PROTOCOL_VERSION {
        return Err(SessionError::Refused(format!(
            "protocol version {}, this agent speaks {PROTOCOL_VERSION}",
            welcome.protocol_version
        )));
    }
    let rig = RigConfig::parse(
        &welcome.rig_config,
        Path::new("(rig config from the coordinator)"),
    )
    .map_err(|e| SessionError::Refused(e.to_string()))?;
    if let Role::Projector(sink) = role {
        sink.welcome(&rig).map_err(SessionError::Refused)?;
        info!(
            session = welcome.session_id,
            "watching the projector schedule"
        );
        return watch(conn, send, recv, sink.clone()).await;
    }
    if welcome.camera_indices.len() != cfg.cameras.len() {
        return Err(SessionError::Refused(
            "welcome does not map every camera".into(),
        ));
    }
    info!(
        session = welcome.session_id,
        cameras = ?welcome.camera_indices,
        "joined the capture"
    );
    run_capture(conn, send, recv, cfg, rig, welcome).await
}

/// A projector host's capture: pings for the clock, the schedule to the sink.
async fn watch(
    conn: quinn::Connection,
    mut send: quinn::SendStream,
    mut recv: quinn::RecvStream,
    sink: Arc<dyn ProjectorSink>,
) -> Result<(), SessionError> {
    let (ctl_tx, mut ctl_rx) = mpsc::unbounded_channel::<AgentMessage>();
    let writer = tokio::spawn(async move {
        while let Some(m) = ctl_rx.recv().await {
            if net::write_message(&mut send, &m).await.is_err() {
                break;
            }
        }
    });
    let pinger = spawn_pinger(ctl_tx.clone());
    let result = loop {
        let msg = match read_control(&mut recv, &conn).await {
            Ok(m) => m,
            Err(e) => break Err(e),
        };
        match &msg {
            CoordinatorMessage::ClockPong {
                agent_sent_ns,
                coordinator_ns,
                ..
            } => sink.clock().pong(*agent_sent_ns, *coordinator_ns),
            CoordinatorMessage::Level(plan) => {
                let _ = ctl_tx.send(AgentMessage::LevelReady { level: plan.index });
                sink.message(&msg);
            }
            CoordinatorMessage::Finish => {
                sink.message(&msg);
                break Ok(());
            }
            CoordinatorMessage::Abort { reason } => {
                sink.message(&msg);
                break Err(SessionError::Lost(format!("the capture stopped: {reason}")));
            }
            _ => sink.message(&msg),
        }
    };
    pinger.abort();
    writer.abort();
    conn.close(close::DONE.into(), b"done");
    result
}

/// Clock pings: a burst of 8, 20 ms apart, then one a second, until the
/// control channel closes; the lowest-delay sample wins ([`Clock::offer`]).
fn spawn_pinger(ctl: mpsc::UnboundedSender<AgentMessage>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        for seq in 0u64.. {
            let m = AgentMessage::ClockPing {
                seq,
                agent_sent_ns: net::now_ns(),
            };
            if ctl.send(m).is_err() {
                break;
            }
            let wait = if seq < 8 { 20 } else { 1000 };
            tokio::time::sleep(Duration::from_millis(wait)).await;
        }
    })
}

/// The next message on the control stream; its end or failure as a lost session.
async fn read_control(
    recv: &mut quinn::RecvStream,
    conn: &quinn::Connection,
) -> Result<CoordinatorMessage, SessionError> {
    match net::read_message::<CoordinatorMessage>(recv, "control message", MAX_CONTROL_MESSAGE)
        .await
    {
        Ok(Some(m)) => Ok(m),
        Ok(None) => Err(SessionError::Lost(
            "the coordinator closed the control stream".into(),
        )),
        Err(e) => Err(SessionError::Lost(match conn.close_reason() {
            Some(r) => r.to_string(),
            None => e.to_string(),
        })),
    }
}

/// What reaches the camera stage, in the order the coordinator sent it: a
/// frame already handed to the camera threads (its exposures, one per
/// camera, still to come), or work for the processing stage.
enum Stage {
    Frame(
        FrameSchedule,
        Vec<oneshot::Receiver<Result<Exposed, String>>>,
    ),
    Pass(Work),
}

/// The exposures of `schedule`'s frame, from its cameras' threads.
///
/// A level's first frame comes ahead of the level's plan (protocol 7). A
/// plan of the frame's level that arrives meanwhile goes to the processing
/// stage at the frame's display start, so that the level is begun (its leak
/// tables: milliseconds an agent at the last levels) while the frame is
/// exposed. Behind the frame, it held back the frame's reports; at once, it
/// fell where the first frames' commands are delivered
/// (`docs/performance.md`, session 31). Any other item that arrives
/// meanwhile is left in `next`, to be handled after the frame.
async fn await_exposures(
    schedule: &FrameSchedule,
    pending: Vec<oneshot::Receiver<Result<Exposed, String>>>,
    stage_rx: &mut mpsc::UnboundedReceiver<Stage>,
    next: &mut Option<Stage>,
    work_tx: &std::sync::mpsc::Sender<Work>,
    clock: &Clock,
) -> Vec<Result<Exposed, String>> {
    let all = async {
        let mut out = Vec::with_capacity(pending.len());
        for rx in pending {
            out.push(
                rx.await
                    .unwrap_or_else(|_| Err("camera thread stopped".into())),
            );
        }
        out
    };
    let FrameKind::Level { level, .. } = schedule.kind else {
        return all.await;
    };
    tokio::pin!(all);
    let until_start = schedule.display_start_ns.saturating_sub(clock.now());
    let start = tokio::time::sleep(std::time::Duration::from_nanos(until_start));
    tokio::pin!(start);
    let mut held: Option<LevelPlan> = None;
    let mut open = true;
    let exposed = loop {
        tokio::select! {
            biased;
            r = &mut all => break r,
            () = &mut start, if held.is_some() => {
                let _ = work_tx.send(Work::Level(held.take().expect("held")));
            }
            s = stage_rx.recv(), if open && next.is_none() && held.is_none() => match s {
                Some(Stage::Pass(Work::Level(plan))) if plan.index == level => held = Some(plan),
                Some(other) => *next = Some(other),
                None => open = false,
            },
        }
    };
    // Exposed before its start came (or the plan came after): the plan
    // still goes before the frame.
    if let Some(plan) = held {
        let _ = work_tx.send(Work::Level(plan));
    }
    exposed
}

async fn run_capture(
    conn: quinn::Connection,
    mut send: quinn::SendStream,
    mut recv: quinn::RecvStream,
    cfg: &AgentConfig,
    rig: RigConfig,
    welcome: common::wire::Welcome,
) -> Result<(), SessionError> {
    let clock = Clock::default();
    let timing = rig.timing.clone();
    let cams: Vec<(u32, bool)> = welcome
        .camera_indices
        .iter()
        .zip(&cfg.cameras)
        .map(|(&i, c)| (i, c.driver == "sim"))
        .collect();
    // Opening a device blocks (GenICam discovery and register reads can take
    // seconds): off the runtime's one thread, which keeps the connection alive.
    let (cameras, bits, real_time, trigger) = (
        cfg.cameras.clone(),
        rig.sensor.bits,
        timing.simulate_exposure_time,
        timing.simulated_trigger,
    );
    if trigger == common::config::SimTrigger::Scheduled {
        for c in cfg.cameras.iter().filter(|c| c.driver != "sim") {
            warn!(
                camera = %c.name,
                driver = %c.driver,
                "timing.simulated_trigger = \"scheduled\" is for simulated cameras: this one is triggered in software"
            );
        }
    }
    let drivers = tokio::task::spawn_blocking(move || {
        cameras
            .iter()
            .map(|c| {
                crate::camera::driver_for(c, bits, real_time, trigger)
                    .map(|d| (c.name.clone(), d))
                    .map_err(|e| format!("camera '{}': {e}", c.name))
            })
            .collect::<Result<Vec<_>, String>>()
    })
    .await
    .map_err(|e| SessionError::Lost(format!("opening the cameras: {e}")))?
    .map_err(SessionError::Lost)?;
    let threads: Vec<CameraThread> = drivers
        .into_iter()
        .map(|(name, driver)| CameraThread::spawn(name, driver, clock.clone()))
        .collect();

    // Control messages out, in order, and column streams. One task writes
    // both, control first: a control message queued before a column stream
    // is in QUIC's buffers before any byte of the columns. (Written from two
    // tasks, a level's last frame report could go out behind its columns,
    // wait for the coordinator to acknowledge them, and hold the next level
    // back: 31 ms, QUIC's acknowledgement delay, at 16 agents.)
    let (ctl_tx, mut ctl_rx) = mpsc::unbounded_channel::<AgentMessage>();
    let (col_tx, mut col_rx) = mpsc::unbounded_channel::<(ColumnHeader, Vec<u8>)>();
    let conn2 = conn.clone();
    let mut writer = tokio::spawn(async move {
        let mut columns_open = true;
        loop {
            tokio::select! {
                biased;
                m = ctl_rx.recv() => match m {
                    Some(m) => net::write_message(&mut send, &m)
                        .await
                        .map_err(|e| e.to_string())?,
                    None => break,
                },
                c = col_rx.recv(), if columns_open => match c {
                    Some((header, blob)) => {
                        let mut s = conn2.open_uni().await.map_err(|e| e.to_string())?;
                        net::write_message(&mut s, &header)
                            .await
                            .map_err(|e| e.to_string())?;
                        net::write_blob(&mut s, &blob)
                            .await
                            .map_err(|e| e.to_string())?;
                        let _ = s.finish();
                    }
                    None => columns_open = false,
                },
            }
        }
        let _ = send.finish();
        Ok::<(), String>(())
    });

    // Processing stage.
    let (out_tx, mut out_rx) = mpsc::unbounded_channel::<Outgoing>();
    let (work_tx, work_rx) = std::sync::mpsc::channel::<Work>();
    let session_id = welcome.session_id;
    let values = welcome.values;
    let rig2 = rig.clone();
    let out_tx2 = out_tx.clone();
    std::thread::Builder::new()
        .name("processing".into())
        .spawn(move || {
            let run = move || match Processor::new(session_id, &rig2, &cams, values) {
                Ok(p) => p.run(work_rx, out_tx2),
                Err(e) => {
                    let _ = out_tx2.send(Outgoing::Failed(e));
                }
            };
            // The stage runs on a worker of a rayon pool of its own: its
            // parallel loops (the HDR merge, the tracker's observations and
            // decisions) then start on the stage's own thread and reach the
            // pool's other threads only when they split. Called from outside
            // a pool, every one of them, however small, was handed to a pool
            // thread and waited for it to be woken: a few times a frame, more
            // at a level's end, each two context switches on a busy host.
            match rayon::ThreadPoolBuilder::new()
                .thread_name(|i| format!("processing-{i}"))
                .build()
            {
                Ok(pool) => pool.install(run),
                Err(_) => run(),
            }
        })
        .expect("spawn processing thread");

    // Outgoing: control messages and column streams, to the writer.
    let ctl = ctl_tx.clone();
    let mut outgoing = tokio::spawn(async move {
        while let Some(o) = out_rx.recv().await {
            match o {
                Outgoing::Control(m) => {
                    let _ = ctl.send(m);
                }
                Outgoing::Columns(header, blob) => {
                    let _ = col_tx.send((header, blob));
                }
                Outgoing::Failed(e) => {
                    let _ = ctl.send(AgentMessage::Error { message: e.clone() });
                    return Err(e);
                }
            }
        }
        Ok::<(), String>(())
    });

    let pinger = spawn_pinger(ctl_tx.clone());

    // Camera stage: frames in order, each camera on its thread, in parallel.
    // A frame is handed to the camera threads the moment its schedule
    // arrives, so that a camera thread waits for the next display window
    // while this stage is still collecting the frame before (back-to-back
    // windows leave it only the slack to do so).
    let (stage_tx, mut stage_rx) = mpsc::unbounded_channel::<Stage>();
    let ctl = ctl_tx.clone();
    let view_lists: Vec<Vec<u32>> = welcome
        .camera_indices
        .iter()
        .map(|&c| rig.views_of(c as usize))
        .collect();
    let stage_clock = clock.clone();
    let stage = tokio::spawn(async move {
        // An item taken from the channel while a frame's exposures were
        // awaited, to be handled next.
        let mut next: Option<Stage> = None;
        loop {
            let s = match next.take() {
                Some(s) => s,
                None => match stage_rx.recv().await {
                    Some(s) => s,
                    None => break,
                },
            };
            let (schedule, pending) = match s {
                Stage::Pass(w) => {
                    if work_tx.send(w).is_err() {
                        break;
                    }
                    continue;
                }
                Stage::Frame(f, pending) => (f, pending),
            };
            let exposed = await_exposures(
                &schedule,
                pending,
                &mut stage_rx,
                &mut next,
                &work_tx,
                &stage_clock,
            )
            .await;
            let mut exposures = Vec::new();
            let mut pixels = Vec::new();
            let mut lost = Vec::new();
            let mut late = Vec::new();
            for ((e, &camera), views) in exposed
                .into_iter()
                .zip(&welcome.camera_indices)
                .zip(&view_lists)
            {
                let e = e.map_err(|e| format!("camera {camera}: {e}"))?;
                for (available, detail) in &e.status {
                    let _ = ctl.send(AgentMessage::CameraStatus {
                        camera,
                        available: *available,
                        detail: detail.clone(),
                    });
                }
                if let Some(why) = &e.lost {
                    lost.push(format!("camera {camera}: {why}"));
                }
                if let Some(why) = &e.not_exposed {
                    late.push(format!("camera {camera}: {why}"));
                }
                // Every view of a camera was exposed with it.
                for &view in views {
                    exposures.push(CameraExposure {
                        camera: view,
                        start_ns: e.start_ns,
                        end_ns: e.end_ns,
                        device_timestamps_ns: e.device_timestamps_ns.clone(),
                        saturated: false,
                    });
                }
                pixels.push(e.pixels);
            }
            let end = schedule.display_start_ns + schedule.window_ns;
            let outside = exposures
                .iter()
                .any(|e| e.start_ns < schedule.display_start_ns || e.end_ns > end);
            if outside || !lost.is_empty() || !late.is_empty() {
                if !lost.is_empty() {
                    warn!(
                        frame = schedule.frame_id,
                        attempt = schedule.attempt,
                        "frame not captured whole ({}); it will be retaken",
                        lost.join("; ")
                    );
                } else if !late.is_empty() {
                    warn!(
                        frame = schedule.frame_id,
                        attempt = schedule.attempt,
                        "bracket not exposed, too late for its display window ({}); the frame will be retaken",
                        late.join("; ")
                    );
                } else {
                    warn!(
                        frame = schedule.frame_id,
                        attempt = schedule.attempt,
                        "exposure outside the display window; the frame will be retaken"
                    );
                }
                let _ = ctl.send(AgentMessage::FrameDone(FrameDone {
                    frame_id: schedule.frame_id,
                    attempt: schedule.attempt,
                    missed: true,
                    cameras: exposures,
                }));
                continue;
            }
            if work_tx
                .send(Work::Frame {
                    schedule,
                    exposures,
                    pixels,
                })
                .is_err()
            {
                break;
            }
        }
        Ok::<(), String>(())
    });

    // Control stream in.
    let result = loop {
        let msg = tokio::select! {
            m = read_control(&mut recv, &conn) => m,
            r = &mut outgoing => {
                break Err(SessionError::Lost(match r {
                    Ok(Err(e)) => format!("this agent failed: {e}"),
                    _ => "the outgoing stage stopped".into(),
                }));
            }
            r = &mut writer => {
                break Err(SessionError::Lost(match r {
                    Ok(Err(e)) => format!("sending to the coordinator failed: {e}"),
                    _ => "the sending stage stopped".into(),
                }));
            }
        };
        let msg = match msg {
            Ok(m) => m,
            Err(e) => break Err(e),
        };
        match msg {
            CoordinatorMessage::ClockPong {
                agent_sent_ns,
                coordinator_ns,
                ..
            } => clock.pong(agent_sent_ns, coordinator_ns),
            CoordinatorMessage::Level(plan) => {
                debug!(level = plan.index, frames = plan.frames.len(), "level");
                let _ = ctl_tx.send(AgentMessage::LevelReady { level: plan.index });
                let _ = stage_tx.send(Stage::Pass(Work::Level(plan)));
            }
            CoordinatorMessage::Frame(f) => {
                let cmd = ExposeCommand {
                    exposures_us: f.exposures_us.clone(),
                    display_start_ns: f.display_start_ns,
                    settle_us: timing.settle_us,
                    readout_us: timing.readout_us,
                    gain: f.gain,
                    armed_ns: clock.now(),
                    window_end_ns: f.display_start_ns + f.window_ns,
                };
                let pending = threads.iter().map(|t| t.submit(cmd.clone())).collect();
                let _ = stage_tx.send(Stage::Frame(f, pending));
            }
            CoordinatorMessage::EndLevel { level } => {
                let _ = stage_tx.send(Stage::Pass(Work::EndLevel(level)));
            }
            CoordinatorMessage::Restore {
                camera,
                level,
                state,
                calibration,
            } => {
                info!(
                    camera,
                    level,
                    bytes = state.len() + calibration.len(),
                    "resuming from the stored state"
                );
                let _ = stage_tx.send(Stage::Pass(Work::Restore {
                    camera,
                    state,
                    calibration,
                }));
            }
            CoordinatorMessage::Ack { level, camera } => {
                debug!(level, camera, "columns durable at the coordinator");
            }
            CoordinatorMessage::Finish => break Ok(()),
            CoordinatorMessage::Abort { reason } => {
                break Err(SessionError::Lost(format!(
                    "the coordinator stopped the capture: {reason}"
                )))
            }
            other => {
                break Err(SessionError::Lost(format!(
                    "unexpected message during a capture: {other:?}"
                )))
            }
        }
    };
    pinger.abort();
    stage.abort();
    outgoing.abort();
    writer.abort();
    drop(ctl_tx);
    match &result {
        // Everything this agent sent was acknowledged before the coordinator finished.
        Ok(()) => conn.close(close::DONE.into(), b"capture finished"),
        Err(SessionError::Lost(e))
        | Err(SessionError::Refused(e))
        | Err(SessionError::Unreachable(e)) => conn.close(close::REFUSED.into(), e.as_bytes()),
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Pixels;
    use common::geometry::BlockGrid;

    fn level_frame(level: u32, display_start_ns: u64) -> FrameSchedule {
        FrameSchedule {
            frame_id: 7,
            attempt: 0,
            kind: FrameKind::Level { level, index: 0 },
            pattern: None,
            exposures_us: vec![1000],
            gain: 1.0,
            display_start_ns,
            window_ns: 2_000_000,
        }
    }

    fn plan(index: u32) -> Stage {
        Stage::Pass(Work::Level(LevelPlan {
            index,
            grid: BlockGrid::Quad { level: 1 },
            frames: Vec::new(),
            last: false,
        }))
    }

    /// Waits (polling) for the next work item, with the coordinator time it came at.
    async fn next_work(rx: &std::sync::mpsc::Receiver<Work>, clock: &Clock) -> (Work, u64) {
        loop {
            if let Ok(w) = rx.try_recv() {
                return (w, clock.now());
            }
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
    }

    /// The plan that comes behind its level's first frame is passed on at
    /// that frame's display start, while the frame is still being exposed
    /// (so ahead of the frame); an item of another kind that comes meanwhile
    /// is kept for after the frame, and a plan of another level is not
    /// taken ahead.
    #[tokio::test(flavor = "current_thread")]
    async fn a_plan_behind_its_levels_first_frame_goes_ahead_of_it_at_the_display_start() {
        let clock = Clock::default();
        let start = clock.now() + 40_000_000;
        let schedule = level_frame(3, start);
        let (stage_tx, mut stage_rx) = mpsc::unbounded_channel();
        let (work_tx, work_rx) = std::sync::mpsc::channel();
        stage_tx.send(plan(3)).unwrap();
        stage_tx.send(Stage::Pass(Work::EndLevel(3))).unwrap();
        stage_tx.send(plan(4)).unwrap();
        let (exposed_tx, exposed_rx) = oneshot::channel();
        let mut next = None;
        let camera = async {
            let (w, at) = next_work(&work_rx, &clock).await;
            assert!(
                matches!(w, Work::Level(ref p) if p.index == 3),
                "the plan first"
            );
            assert!(
                at >= start,
                "the plan passed on {} ms before the display start",
                (start - at) as f64 * 1e-6
            );
            // Exposed only now: the plan went ahead of the frame.
            let _ = exposed_tx.send(Ok(Exposed::new(
                start,
                start + 1_000_000,
                Pixels::Simulated,
            )));
        };
        let (exposed, ()) = tokio::join!(
            await_exposures(
                &schedule,
                vec![exposed_rx],
                &mut stage_rx,
                &mut next,
                &work_tx,
                &clock
            ),
            camera
        );
        assert_eq!(exposed.len(), 1);
        assert!(exposed[0].is_ok());
        assert!(
            matches!(next, Some(Stage::Pass(Work::EndLevel(3)))),
            "the end of level kept for after the frame"
        );
        assert!(work_rx.try_recv().is_err(), "nothing else passed on");
        assert!(
            matches!(stage_rx.try_recv(), Ok(Stage::Pass(Work::Level(ref p))) if p.index == 4),
            "level 4's plan left in the channel"
        );
    }

    /// A plan of the frame's level that comes only after the frame was
    /// exposed still goes before it, and a frame that is not a level's takes
    /// nothing from the channel.
    #[tokio::test(flavor = "current_thread")]
    async fn a_plan_is_passed_on_before_a_frame_exposed_ahead_of_its_start_and_other_frames_take_nothing(
    ) {
        let clock = Clock::default();
        let far = clock.now() + 60_000_000_000;
        let (stage_tx, mut stage_rx) = mpsc::unbounded_channel();
        let (work_tx, work_rx) = std::sync::mpsc::channel();
        let mut next = None;

        // Exposed (here: reported) long before its display start, the plan
        // already in: the plan goes when the frame is done, not a minute later.
        stage_tx.send(plan(2)).unwrap();
        let (tx, rx) = oneshot::channel();
        let early = level_frame(2, far);
        let report = async {
            tokio::time::sleep(Duration::from_millis(20)).await;
            let _ = tx.send(Ok(Exposed::new(far, far, Pixels::Simulated)));
        };
        let (exposed, ()) = tokio::join!(
            await_exposures(&early, vec![rx], &mut stage_rx, &mut next, &work_tx, &clock),
            report
        );
        assert!(exposed[0].is_ok());
        assert!(matches!(work_rx.try_recv(), Ok(Work::Level(p)) if p.index == 2));
        assert!(next.is_none());

        // A flood frame: the plan stays where it is.
        stage_tx.send(plan(5)).unwrap();
        let (tx, rx) = oneshot::channel();
        let _ = tx.send(Err("gone".to_string()));
        let flood = FrameSchedule {
            kind: FrameKind::Flood,
            ..level_frame(0, clock.now())
        };
        let exposed =
            await_exposures(&flood, vec![rx], &mut stage_rx, &mut next, &work_tx, &clock).await;
        assert_eq!(exposed[0].as_ref().err().map(String::as_str), Some("gone"));
        assert!(work_rx.try_recv().is_err());
        assert!(next.is_none());
        assert!(matches!(stage_rx.try_recv(), Ok(Stage::Pass(Work::Level(p))) if p.index == 5));
    }
}
