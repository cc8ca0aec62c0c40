//! The networked runtime end to end: `coordinator capture` and `node-agent run`
//! processes on loopback, certificates from `coordinator rig`, T read back from
//! the store and held against the simulated scene's ground truth.

use common::capture::evaluate;
use common::config::SimTrigger;
use common::geometry::BlockGrid;
use common::net::{self, Liveness, RigPki};
use common::relight::Reconstruction;
use common::sim::{SceneKind, SimScene};
use common::store::Store;
use common::transport::Transport;
use common::wire::{
    self, AgentMessage, CameraInfo, ColumnContent, ColumnHeader, CoordinatorMessage, Join,
    PROTOCOL_VERSION,
};
use e2e::{
    assert_same_transport, bin, in_process, real_time_rig, run_ok, small_rig, wait,
    wait_for_levels, Rig,
};
use std::process::Command;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[test]
fn four_agents_capture_the_truth_and_match_the_in_process_capture() {
    let rig = Rig::new("four", real_time_rig(4));
    e2e::run_capture(&rig, 4);

    // The stored T against the ground truth, with the capture core's thresholds.
    let store = Store::open(&rig.store()).unwrap();
    assert!(store.manifest.complete);
    let t = store.read_transport().unwrap();
    let scene = Arc::new(SimScene::build(rig.cfg.scene_params()).unwrap());
    let e = evaluate(&scene, &t, Reconstruction::Bicubic, 8, 9);
    println!(
        "networked, 4 agents: dual {:.4}, relight {:?}, energy {:.4}",
        e.dual_rel_rmse, e.relight_rel_rmse_per_camera, e.energy_ratio
    );
    assert!(e.dual_rel_rmse < 0.02, "{e:?}");
    for err in &e.relight_rel_rmse_per_camera {
        assert!(*err < 0.03, "{e:?}");
    }
    assert!((e.energy_ratio - 1.0).abs() < 0.01, "{e:?}");

    // The same seed in one process: the same entries, values equal up to the
    // f16 encoding of the columns.
    assert_same_transport(&t, &in_process(&rig.cfg, &scene));

    // Frame timing: every exposure inside its frame's display window, and the
    // cameras really took the bracket's time.
    let frames = e2e::read_timing(&rig.timing());
    let mut exposures = 0;
    for f in &frames {
        let bracket_ns: u64 = f.exposures_us.iter().map(|e| e * 1000).sum();
        for x in &f.used {
            let (s, e) = (x.start_ns, x.end_ns);
            assert!(
                s >= f.start_ns && e <= f.end_ns,
                "exposure {s}..{e} outside {}..{}",
                f.start_ns,
                f.end_ns
            );
            assert!(e - s >= bracket_ns, "exposure of {} ns", e - s);
            exposures += 1;
        }
    }
    let showings = frames.iter().filter(|f| f.attempt == 0).count();
    assert!(
        exposures >= 4 * showings,
        "{exposures} exposures for {showings} frames"
    );
}

#[test]
fn scheduled_triggers_start_every_bracket_at_its_window_and_measure_the_same_t() {
    let mut cfg = real_time_rig(2);
    cfg.timing.simulated_trigger = SimTrigger::Scheduled;
    cfg.timing.settle_us = 300;
    let rig = Rig::new("scheduled", cfg);
    e2e::run_capture(&rig, 2);
    let scene = Arc::new(SimScene::build(rig.cfg.scene_params()).unwrap());
    let t = Store::open(&rig.store()).unwrap().read_transport().unwrap();
    assert_same_transport(&t, &in_process(&rig.cfg, &scene));
    // A camera armed ahead starts at its window's start and the pattern's
    // settling, to the nanosecond, whenever its thread wakes; only a command
    // that reached it after that time starts later (a software trigger
    // starts on time only by chance: the thread wakes microseconds late).
    let (mut on_time, mut used) = (0, 0);
    for f in e2e::read_timing(&rig.timing()) {
        let bracket_ns: u64 = f.exposures_us.iter().map(|e| (e + 100) * 1000).sum();
        for x in &f.used {
            let trigger = f.start_ns + 300_000;
            assert!(
                x.start_ns >= trigger && x.end_ns <= f.end_ns,
                "exposure {}..{} of trigger {trigger} in {}..{}",
                x.start_ns,
                x.end_ns,
                f.start_ns,
                f.end_ns
            );
            assert_eq!(x.end_ns - x.start_ns, bracket_ns);
            on_time += (x.start_ns == trigger) as usize;
            used += 1;
        }
    }
    assert!(
        on_time * 10 >= used * 9,
        "{on_time} of {used} exposures started at their trigger"
    );
}

/// Runs an agent that must be refused: it exits with failure; returns its log.
fn refused(rig: &Rig, name: &str, config: &std::path::Path) -> String {
    let mut a = rig.spawn_agent(name, config);
    let s = wait(&mut a, Duration::from_secs(20)).expect("the refused agent hangs");
    assert!(!s.success(), "{name} was not refused");
    rig.log(name)
}

#[test]
fn agents_from_another_ca_or_not_listed_are_refused_and_the_listed_one_captures() {
    let mut cfg = small_rig(1, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    let rig = Rig::new("refused", cfg);
    let other = rig.dir.path().join("other-ca");
    run_ok(
        Command::new(bin("coordinator"))
            .args(["rig", "init"])
            .arg(&other),
    );
    e2e::issue_cert(&other, "agent-0");
    e2e::issue_cert(&rig.pki, "intruder");
    let (ours, theirs) = (RigPki::new(&rig.pki), RigPki::new(&other));
    let mut coordinator = rig.start_coordinator();

    // A certificate another CA signed, for a listed name.
    let forged = rig.agent_config(
        "agent-0",
        &theirs.agent_cert("agent-0"),
        &theirs.agent_key("agent-0"),
        &ours.ca_cert(),
    );
    let log = refused(&rig, "forged", &forged);
    assert!(log.contains("refused") && log.contains("TLS"), "{log}");

    // A certificate of the rig CA for a name the rig config does not list.
    let unlisted = rig.agent_config(
        "intruder",
        &ours.agent_cert("intruder"),
        &ours.agent_key("intruder"),
        &ours.ca_cert(),
    );
    let log = refused(&rig, "intruder", &unlisted);
    assert!(log.contains("'intruder' is not in the rig config"), "{log}");

    // An agent that trusts another CA does not accept this coordinator.
    let wrong_root = rig.agent_config(
        "agent-0",
        &ours.agent_cert("agent-0"),
        &ours.agent_key("agent-0"),
        &theirs.ca_cert(),
    );
    let log = refused(&rig, "wrong-root", &wrong_root);
    assert!(log.contains("TLS"), "{log}");

    // The listed agent with its own certificate captures.
    let mut a = rig.start_agent("agent-0");
    let s = wait(&mut coordinator, Duration::from_secs(60));
    assert!(
        s.is_some_and(|s| s.success()),
        "{}\n{}",
        rig.log("coordinator"),
        rig.log("agent-0")
    );
    assert!(wait(&mut a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    let log = rig.log("coordinator");
    assert!(log.contains("TLS handshake"), "{log}");
    assert!(log.contains("not in the rig config"), "{log}");
    assert!(Store::open(&rig.store()).unwrap().manifest.complete);
}

/// A hand-driven agent-1: connected with its certificate, not joined yet.
struct RawAgent {
    ep: quinn::Endpoint,
    conn: quinn::Connection,
    send: quinn::SendStream,
    recv: quinn::RecvStream,
}

impl RawAgent {
    async fn connect(rig: &Rig) -> RawAgent {
        let p = RigPki::new(&rig.pki);
        let client = net::client_config(
            &p.ca_cert(),
            &p.agent_cert("agent-1"),
            &p.agent_key("agent-1"),
            Liveness::default(),
        )
        .unwrap();
        let mut ep = quinn::Endpoint::client("127.0.0.1:0".parse().unwrap()).unwrap();
        ep.set_default_client_config(client);
        let conn = ep
            .connect(rig.addr.parse().unwrap(), net::COORDINATOR_NAME)
            .unwrap()
            .await
            .unwrap();
        let (send, recv) = conn.open_bi().await.unwrap();
        RawAgent {
            ep,
            conn,
            send,
            recv,
        }
    }

    /// Joins declaring `cameras` (name, width, height); the coordinator's answer.
    async fn join(&mut self, cameras: &[(&str, u32, u32)]) -> CoordinatorMessage {
        let join = AgentMessage::Join(Join {
            protocol_version: PROTOCOL_VERSION,
            agent: "agent-1".into(),
            software: "test".into(),
            cameras: cameras
                .iter()
                .map(|&(name, width, height)| CameraInfo {
                    name: name.into(),
                    width,
                    height,
                    driver: "sim".into(),
                })
                .collect(),
        });
        net::write_message(&mut self.send, &join).await.unwrap();
        match net::read_message(&mut self.recv, "welcome", wire::MAX_CONTROL_MESSAGE).await {
            Ok(Some(m)) => m,
            // Refused, and the close overtook the reject message.
            _ => CoordinatorMessage::Reject {
                reason: match self.conn.close_reason() {
                    Some(quinn::ConnectionError::ApplicationClosed(a)) => {
                        String::from_utf8_lossy(&a.reason).into_owned()
                    }
                    other => format!("{other:?}"),
                },
            },
        }
    }

    /// Joins with agent-1's own camera; returns the session id.
    async fn join_as_configured(&mut self, rig: &Rig) -> u64 {
        let c = &rig.cfg.cameras[1];
        match self.join(&[(&c.name, c.width, c.height)]).await {
            CoordinatorMessage::Welcome(w) => w.session_id,
            other => panic!("{other:?}"),
        }
    }

    /// The reason the coordinator closed the connection.
    async fn closed(self) -> String {
        let reason = match tokio::time::timeout(Duration::from_secs(10), self.conn.closed()).await {
            Ok(quinn::ConnectionError::ApplicationClosed(a)) => {
                String::from_utf8_lossy(&a.reason).into_owned()
            }
            other => format!("{other:?}"),
        };
        self.ep.close(0u32.into(), b"");
        reason
    }
}

/// Connects as agent-1, optionally joins, sends `bytes` on the control stream
/// and returns the reason the coordinator closed the connection.
async fn send_bad(rig: &Rig, join_first: bool, bytes: Vec<u8>, finish: bool) -> String {
    let mut a = RawAgent::connect(rig).await;
    if join_first {
        a.join_as_configured(rig).await;
    }
    a.send.write_all(&bytes).await.unwrap();
    if finish {
        a.send.finish().unwrap();
    }
    a.closed().await
}

/// Joins as agent-1 and sends a column stream with `header` (and a small blob).
async fn send_columns(rig: &Rig, header: impl FnOnce(u64) -> ColumnHeader) -> String {
    let mut a = RawAgent::connect(rig).await;
    let session = a.join_as_configured(rig).await;
    let mut s = a.conn.open_uni().await.unwrap();
    net::write_message(&mut s, &header(session)).await.unwrap();
    let _ = net::write_blob(&mut s, &[0u8; 16]).await;
    let _ = s.finish();
    a.closed().await
}

#[test]
fn malformed_truncated_and_oversized_messages_close_only_their_connection() {
    let mut cfg = small_rig(2, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    let rig = Rig::new("malformed", cfg);
    let mut coordinator = rig.start_coordinator();
    let rt = tokio::runtime::Runtime::new().unwrap();
    // Give the coordinator a moment to bind.
    std::thread::sleep(Duration::from_millis(500));
    let garbage = vec![5, 0, 0, 0, 0xff, 0xff, 0xff, 0xff, 0xff];
    let r = rt.block_on(send_bad(&rig, false, garbage, false));
    assert!(r.contains("malformed join message"), "{r}");
    let mut truncated = vec![100, 0, 0, 0];
    truncated.extend([0u8; 10]);
    let r = rt.block_on(send_bad(&rig, false, truncated, true));
    assert!(r.contains("truncated: 10 of 100 bytes"), "{r}");
    let r = rt.block_on(send_bad(&rig, false, vec![0xff, 0xff, 0xff, 0x7f], false));
    assert!(r.contains("over the limit"), "{r}");
    // After a successful join, on the control stream.
    let r = rt.block_on(send_bad(&rig, true, vec![0xff, 0xff, 0xff, 0x7f], false));
    assert!(
        r.contains("control message of 2147483647 bytes is over the limit"),
        "{r}"
    );
    let r = rt.block_on(send_bad(&rig, true, vec![3, 0, 0, 0, 0x7f, 0, 0], false));
    assert!(r.contains("malformed control message"), "{r}");

    // Columns for another agent's camera, or for one that does not exist.
    let columns = |camera, level| {
        move |session_id| ColumnHeader {
            session_id,
            camera,
            level,
            content: ColumnContent::Entries {
                grid: BlockGrid::Quad { level: 0 },
            },
            part: 0,
            parts: 1,
            entries: 1,
        }
    };
    let r = rt.block_on(send_columns(&rig, columns(0, 0)));
    assert!(
        r.contains("sent columns for camera 0, which it did not declare (it drives [1])"),
        "{r}"
    );
    let r = rt.block_on(send_columns(&rig, columns(u32::MAX, 0)));
    assert!(r.contains("did not declare"), "{r}");
    // A path in a camera name: refused at the join, nothing written for it.
    let r = rt.block_on(async {
        let mut a = RawAgent::connect(&rig).await;
        let answer = a.join(&[("../../../escaped", 24, 18)]).await;
        a.ep.close(0u32.into(), b"");
        answer
    });
    assert!(
        matches!(&r, CoordinatorMessage::Reject { reason } if reason.contains("declares cameras [\"../../../escaped\"]")),
        "{r:?}"
    );
    let outside = rig.dir.path().parent().unwrap().join("escaped");
    assert!(!outside.exists());

    // The coordinator still serves: the real agents join and capture.
    let mut agents = [rig.start_agent("agent-0"), rig.start_agent("agent-1")];
    let s = wait(&mut coordinator, Duration::from_secs(60));
    assert!(
        s.is_some_and(|s| s.success()),
        "{}\n{}",
        rig.log("coordinator"),
        rig.log("agent-0")
    );
    for a in &mut agents {
        assert!(wait(a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    }
}

#[test]
fn a_vanished_agent_that_does_not_rejoin_stops_the_capture_naming_it_and_the_store_stays_readable()
{
    let mut cfg = real_time_rig(2);
    // The capture pauses for a lost agent this long, then stops.
    cfg.network.rejoin_timeout_s = 3.0;
    // Longer exposures: the capture lasts long enough to kill an agent mid-way.
    cfg.capture.bracket.exposures_us = vec![1000, 4000, 16000];
    cfg.sensor.sensitivity /= 5.0;
    let rig = Rig::new("vanish", cfg);
    let mut coordinator = rig.start_coordinator();
    let mut a0 = rig.start_agent("agent-0");
    let mut a1 = rig.start_agent("agent-1");
    // Wait until some level is durable, then kill agent-1 without warning.
    let t = Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "{}",
            rig.log("coordinator")
        );
        if let Ok(s) = Store::open(&rig.store()) {
            if s.manifest.cameras.iter().all(|c| c.levels.len() >= 2) {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    a1.kill().unwrap();
    let killed = Instant::now();
    a1.wait().unwrap();
    let s = wait(&mut coordinator, Duration::from_secs(30)).expect("the coordinator hangs");
    let detected = killed.elapsed();
    println!("agent-1 killed: the coordinator stopped after {detected:?}");
    assert!(!s.success());
    let log = rig.log("coordinator");
    assert!(
        log.contains("agent 'agent-1' was lost during level")
            && log.contains("did not rejoin within 3 s"),
        "{log}"
    );
    // The idle timeout (2 s), then the rejoin deadline (3 s).
    assert!(detected >= Duration::from_secs(3), "{detected:?}");
    assert!(detected < Duration::from_secs(11), "{detected:?}");
    // The other agent is told and stops; what was acknowledged reads back.
    let s = wait(&mut a0, Duration::from_secs(10)).expect("agent-0 hangs");
    assert!(!s.success());
    assert!(
        rig.log("agent-0").contains("agent-1"),
        "{}",
        rig.log("agent-0")
    );
    let store = Store::open(&rig.store()).unwrap();
    assert!(!store.manifest.complete);
    let t = store.read_transport().unwrap();
    assert!(t.cameras.iter().all(|c| c.nnz() > 0));
}

#[test]
fn an_agent_started_before_the_coordinator_retries_until_it_is_up() {
    let mut cfg = small_rig(1, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    let rig = Rig::new("early", cfg);
    let mut a = rig.start_agent("agent-0");
    // Nobody listens yet: the agent backs off and tries again.
    std::thread::sleep(Duration::from_millis(2500));
    assert!(a.try_wait().unwrap().is_none(), "{}", rig.log("agent-0"));
    let mut coordinator = rig.start_coordinator();
    let s = wait(&mut coordinator, Duration::from_secs(60));
    assert!(
        s.is_some_and(|s| s.success()),
        "{}\n{}",
        rig.log("coordinator"),
        rig.log("agent-0")
    );
    assert!(wait(&mut a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    assert!(
        rig.log("agent-0").contains("not reachable"),
        "{}",
        rig.log("agent-0")
    );
}

#[test]
fn a_missing_agent_is_named_when_the_join_times_out() {
    let mut cfg = small_rig(2, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    cfg.network.join_timeout_s = 2.0;
    let rig = Rig::new("missing", cfg);
    let mut coordinator = rig.start_coordinator();
    let mut a = rig.start_agent("agent-0");
    let s = wait(&mut coordinator, Duration::from_secs(30)).expect("coordinator hangs");
    assert!(!s.success());
    let log = rig.log("coordinator");
    assert!(
        log.contains("agents [\"agent-1\"] did not join within 2 s (1 of 2 joined"),
        "{log}"
    );
    let s = wait(&mut a, Duration::from_secs(10)).expect("agent hangs");
    assert!(!s.success());
}

/// The coordinator SIGKILLed twice (during calibration, and in the middle of a
/// level) and resumed each time: the agents reconnect by themselves and the
/// stored T equals an uninterrupted capture's.
#[test]
fn a_coordinator_killed_and_resumed_yields_the_uninterrupted_t() {
    let rig = Rig::new("resume", real_time_rig(2));
    let mut agents: Vec<_> = (0..2)
        .map(|i| rig.start_persistent_agent(&format!("agent-{i}")))
        .collect();
    let progress = || {
        Store::open(&rig.store())
            .map(|s| s.manifest.progress.len())
            .unwrap_or(0)
    };
    let mut coordinator = rig.start_coordinator();
    // Killed once right after the store exists, once after 3 stored levels.
    for (i, (levels, extra_ms)) in [(0usize, 150u64), (3, 40)].into_iter().enumerate() {
        wait_for_levels(
            &rig,
            &mut coordinator,
            levels,
            Duration::from_millis(extra_ms),
        );
        coordinator.kill().unwrap();
        coordinator.wait().unwrap();
        println!("kill {i}: after {} stored levels", progress());
        coordinator = rig.resume_coordinator();
    }
    let s = wait(&mut coordinator, Duration::from_secs(120));
    assert!(
        s.is_some_and(|s| s.success()),
        "{}\n{}",
        rig.log("coordinator"),
        rig.log("agent-0")
    );
    for a in &mut agents {
        a.kill().unwrap();
        a.wait().unwrap();
    }
    assert!(rig.log("coordinator").contains("resuming after level"));
    e2e::assert_stored_t_is_undisturbed(&rig);
}

/// The capture's last level is stored without checkpoints (nothing is
/// resumed after it); with renormalisation, a coordinator stopped after that
/// level and before the store is complete is resumed only to finish: no frame
/// is shown again, and the T is the same.
#[test]
fn after_the_last_level_a_resumed_capture_only_finishes() {
    let mut cfg = small_rig(2, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    cfg.capture.renormalise = true;
    let rig = Rig::new("last-level", cfg);
    e2e::run_capture(&rig, 2);
    let store = Store::open(&rig.store()).unwrap();
    let done = store.read_transport().unwrap();
    let last = store.manifest.progress.last().unwrap().clone();
    assert!(
        last.last && store.manifest.complete,
        "{:?}",
        store.manifest.progress
    );
    assert!(store.manifest.progress[..store.manifest.progress.len() - 1]
        .iter()
        .all(|p| !p.last));
    for (i, cam) in store.manifest.cameras.iter().enumerate() {
        let (final_level, earlier) = cam.levels.split_last().unwrap();
        assert_eq!(final_level.level, last.level);
        assert!(!final_level.checkpoint, "camera {i}: {final_level:?}");
        assert!(!rig
            .store()
            .join(&final_level.path)
            .join("state.bin")
            .exists());
        assert!(
            earlier.iter().all(|l| l.checkpoint),
            "camera {i}: {earlier:?}"
        );
        assert!(store.read_checkpoint(i, last.level).is_err());
    }
    // What a crash after the last level's write and before the end leaves.
    let manifest = rig.store().join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&manifest).unwrap()).unwrap();
    m["complete"] = serde_json::Value::Bool(false);
    std::fs::write(&manifest, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    e2e::run_resumed_capture(&rig, 2);
    let log = rig.log("coordinator");
    assert!(
        log.contains("every level is stored: finishing the capture"),
        "{log}"
    );
    let resumed = Store::open(&rig.store()).unwrap();
    assert!(resumed.manifest.complete);
    assert_eq!(resumed.manifest.progress.last(), Some(&last));
    // (Renormalised again: the scale of an already renormalised pixel is 1.)
    let again = resumed.read_transport().unwrap();
    for (a, b) in done.cameras.iter().zip(&again.cameras) {
        for (la, lb) in a.levels.iter().zip(&b.levels) {
            assert_eq!(la.pixels, lb.pixels);
            for (va, vb) in la.values.iter().zip(&lb.values) {
                for ch in 0..3 {
                    assert!(
                        (va[ch] - vb[ch]).abs() <= 1e-5 * va[ch].abs().max(1e-6),
                        "{va:?} {vb:?}"
                    );
                }
            }
        }
    }
}

/// A camera moved to a new pose and captured again is appended to the store
/// (the paper's gantry, Figure 11): the earlier cameras are untouched, the new
/// one matches its own ground truth.
#[test]
fn a_capture_from_a_new_pose_is_appended_to_the_store() {
    let mut first = small_rig(2, (32, 24), (24, 18));
    first.scene.kind = SceneKind::Plane;
    let rig = Rig::new("append-a", first);
    e2e::run_capture(&rig, 2);
    let before = Store::open(&rig.store()).unwrap().read_transport().unwrap();

    let mut moved = rig.cfg.clone();
    moved.set_cameras(1, 24, 18);
    moved.cameras[0].pose = Some(common::sim::CameraPose {
        azimuth_deg: 60.0,
        elevation_deg: 40.0,
        distance: 1.6,
    });
    let rig2 = Rig::new("append-b", moved);
    let log = std::fs::File::create(rig2.dir.path().join("coordinator.log")).unwrap();
    let mut c = Command::new(bin("coordinator"))
        .arg("capture")
        .arg("--config")
        .arg(&rig2.config_path)
        .arg("--append")
        .arg(rig.store())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut a = rig2.start_agent("agent-0");
    assert!(
        wait(&mut c, Duration::from_secs(60)).is_some_and(|s| s.success()),
        "{}",
        rig2.log("coordinator")
    );
    assert!(wait(&mut a, Duration::from_secs(10)).is_some_and(|s| s.success()));

    let store = Store::open(&rig.store()).unwrap();
    assert!(store.manifest.complete);
    assert_eq!(store.manifest.cameras.len(), 3);
    assert_eq!(store.manifest.appended.len(), 1);
    assert_eq!(
        store.manifest.cameras[2].pose.as_ref().unwrap().azimuth_deg,
        60.0
    );
    let after = store.read_transport().unwrap();
    assert_eq!(after.cameras[..2], before.cameras[..]);
    let scene = SimScene::build(rig2.cfg.scene_params()).unwrap();
    let only_new = Transport {
        projector: after.projector,
        cameras: vec![after.cameras[2].clone()],
    };
    let e = evaluate(&scene, &only_new, Reconstruction::Bicubic, 4, 9);
    println!("appended camera: relight {:.4}", e.relight_rel_rmse);
    assert!(e.relight_rel_rmse < 0.05, "{e:?}");
}

#[test]
fn an_agent_killed_mid_level_and_restarted_rejoins_and_the_t_is_the_undisturbed_one() {
    let mut cfg = real_time_rig(2);
    cfg.capture.bracket.exposures_us = vec![200, 800, 3200, 12800];
    cfg.sensor.sensitivity /= 4.0;
    let rig = Rig::new("rejoin", cfg);
    let mut coordinator = rig.start_coordinator();
    let mut a0 = rig.start_agent("agent-0");
    let mut a1 = rig.start_agent("agent-1");
    // Twice: once restarted at once (its old connection not yet timed out),
    // once after the coordinator noticed the loss.
    for (levels, pause) in [(2, Duration::ZERO), (4, Duration::from_secs(3))] {
        wait_for_levels(&rig, &mut coordinator, levels, Duration::from_millis(60));
        a1.kill().unwrap();
        a1.wait().unwrap();
        std::thread::sleep(pause);
        a1 = rig.start_agent("agent-1");
    }
    let s = wait(&mut coordinator, Duration::from_secs(120));
    let log = rig.log("coordinator");
    assert!(s.is_some_and(|s| s.success()), "{log}");
    for a in [&mut a0, &mut a1] {
        assert!(wait(a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    }
    let rejoins: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("rejoined after"))
        .collect();
    println!("{}", rejoins.join("\n"));
    assert_eq!(rejoins.len(), 2, "{log}");
    assert!(rejoins
        .iter()
        .all(|l| l.starts_with("agent agent-1 was lost during level")));
    e2e::assert_stored_t_is_undisturbed(&rig);
}

/// Two agents stalled together (SIGSTOP, as a host's stall does) miss the same
/// windows: each frame they missed is shown again once, for both, not once
/// per agent. The stored T is the undisturbed one.
#[test]
fn agents_that_miss_the_same_window_are_shown_the_frame_again_together() {
    let rig = Rig::new("stall", real_time_rig(3));
    let mut coordinator = rig.start_coordinator();
    let mut agents: Vec<_> = (0..3)
        .map(|i| rig.start_agent(&format!("agent-{i}")))
        .collect();
    let pids: Vec<u32> = agents[..2].iter().map(|a| a.id()).collect();
    // Twice, in two levels: once is luck, twice a rule.
    for levels in [2, 4] {
        wait_for_levels(&rig, &mut coordinator, levels, Duration::from_millis(20));
        e2e::signal("-STOP", &pids);
        std::thread::sleep(Duration::from_millis(80));
        e2e::signal("-CONT", &pids);
    }
    let s = wait(&mut coordinator, Duration::from_secs(120));
    assert!(s.is_some_and(|s| s.success()), "{}", rig.log("coordinator"));
    for a in &mut agents {
        assert!(wait(a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    }
    let showings = e2e::read_timing(&rig.timing());
    let retakes: Vec<Vec<&str>> = showings
        .iter()
        .filter(|s| s.attempt > 0)
        .map(|s| s.used.iter().map(|e| e.agent.as_str()).collect())
        .collect();
    println!("showings again, by the agents that used them: {retakes:?}");
    assert!(
        retakes
            .iter()
            .any(|a| a.contains(&"agent-0") && a.contains(&"agent-1")),
        "no frame was shown again for both stalled agents at once: {retakes:?}"
    );
    e2e::assert_stored_t_is_undisturbed(&rig);
}

/// A loss pauses the schedule, but not a connected agent's retake of a frame
/// in flight at the loss. agent-0 stalls for 80 ms (SIGSTOP, as a host's
/// stall does) as agent-1 stops for 4 s, past the 2 s idle timeout: agent-0
/// misses the windows in flight; those frames are complete, and their retakes
/// scheduled, only once agent-1 is declared lost. Until then the coordinator
/// does not know: it fills its pipeline (`timing.pipeline_depth` frames
/// ahead of agent-1's last report), and that is all. So from a second after
/// the stop the projector shows only those retakes, for agent-0 alone, and no
/// new frame; then agent-1 (a deployed agent, which reconnects) rejoins and
/// the T is the undisturbed one.
#[test]
fn a_connected_agents_retake_of_a_frame_in_flight_at_a_loss_is_shown_during_the_pause() {
    // Levels of many frames (a stop at a level's end would find none in
    // flight), with 10 ms of slack and 4 frames ahead: on a loaded host the
    // frames in flight at the stop are then rarely retakes for one agent,
    // while agent-0's 80 ms stall still misses every window in it.
    let mut cfg = real_time_rig(2);
    (cfg.projector.width, cfg.projector.height) = (128, 96);
    cfg.timing.slack_us = Some(10_000);
    cfg.timing.min_slack_us = 10_000;
    cfg.timing.pipeline_depth = 4;
    let rig = Rig::new("pause-retake", cfg);
    // Killed (and so never left stopped) however the test ends.
    let mut procs = e2e::netns::Guard(vec![
        rig.start_coordinator(),
        rig.start_agent("agent-0"),
        rig.start_persistent_agent("agent-1"),
    ]);
    let (a0, a1) = (procs.0[1].id(), procs.0[2].id());
    // Inside level 5's frames (about 50, of 6 ms each), which start 5 ms
    // after it is planned: a stop between levels would find none in flight.
    // (Not `wait_for_levels`: on a loaded host level 4 can be stored before
    // level 5's first frame is shown.)
    let t = Instant::now();
    while !rig.log("coordinator").lines().any(|l| {
        let plain = strip_ansi(l);
        plain.contains("level planned") && plain.contains(" level=5 ")
    }) {
        assert!(
            t.elapsed() < Duration::from_secs(60) && procs.0[0].try_wait().unwrap().is_none(),
            "level 5 was not planned:\n{}",
            rig.log("coordinator")
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    std::thread::sleep(Duration::from_millis(40));
    e2e::signal("-STOP", &[a0, a1]);
    let stop_ns = common::net::now_ns();
    std::thread::sleep(Duration::from_millis(80));
    e2e::signal("-CONT", &[a0]);
    std::thread::sleep(Duration::from_secs(4));
    let back_ns = common::net::now_ns();
    e2e::signal("-CONT", &[a1]);
    let s = wait(&mut procs.0[0], Duration::from_secs(120));
    let log = rig.log("coordinator");
    assert!(
        s.is_some_and(|s| s.success()),
        "{log}\n{}",
        rig.log("agent-1")
    );
    assert!(wait(&mut procs.0[1], Duration::from_secs(10)).is_some_and(|s| s.success()));
    assert!(
        log.lines()
            .any(|l| l.starts_with("agent agent-1 was lost during level")
                && l.contains("rejoined after")),
        "no rejoin of agent-1 in:\n{log}"
    );

    let showings = e2e::read_timing(&rig.timing());
    // What the coordinator could schedule before it knew was scheduled well
    // within a second (a pipeline of small frames).
    let known_ns = stop_ns + 1_000_000_000;
    let (paused, breaches) = e2e::shown_in_pause(&showings, known_ns, back_ns, "agent-0");
    let described: Vec<String> = paused.iter().map(|f| f.describe(stop_ns)).collect();
    println!("shown during the pause (times from the stop): {described:?}");
    let around: Vec<String> = showings
        .iter()
        .filter(|f| f.start_ns + 300_000_000 > stop_ns && f.start_ns < known_ns)
        .map(|f| f.describe(stop_ns))
        .collect();
    println!("shown around the stop: {around:?}");
    assert!(
        breaches.is_empty(),
        "a new frame, or one for agent-1, shown during the pause: {described:?}"
    );
    // The retakes wait for the loss (the idle timeout after the stop).
    assert!(
        paused.iter().any(|f| !f.used.is_empty()),
        "agent-0's missed frames were not shown again during the pause: {described:?}"
    );
    e2e::assert_stored_t_is_undisturbed(&rig);
}

/// A log line without its terminal colours.
fn strip_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\x1b' {
            // CSI: ESC [ parameters, up to a final letter.
            for c in chars.by_ref() {
                if c.is_ascii_alphabetic() {
                    break;
                }
            }
        } else {
            out.push(c);
        }
    }
    out
}

/// Brackets planned far too short (a margin far below 1): bright level frames
/// saturate at their shortest exposure; each is shown again for the agents
/// whose cameras saturated, with every calibrated exposure, and used only by
/// those cameras. The stored T is the in-process capture's with the same
/// settings, which takes the same frames again.
#[test]
fn frames_brighter_than_their_planned_bracket_are_taken_again_and_t_is_unchanged() {
    let mut cfg = real_time_rig(2);
    cfg.capture.bracket_margin = 1e-4;
    let rig = Rig::new("short-brackets", cfg);
    e2e::run_capture(&rig, 2);
    let scene = Arc::new(SimScene::build(rig.cfg.scene_params()).unwrap());
    let mut cams: Vec<common::sim::SimCamera> = (0..2)
        .map(|i| {
            common::sim::SimCamera::for_rig(
                scene.clone(),
                i,
                i,
                rig.cfg.sensor.clone(),
                rig.cfg.scene.seed,
            )
        })
        .collect();
    let reference = common::capture::capture_in_process(&mut cams, &rig.cfg.capture, &mut |_| {});
    assert!(
        reference.stats.bracket_retakes > 0,
        "the short margin made no frame saturate"
    );
    let t = Store::open(&rig.store()).unwrap().read_transport().unwrap();
    assert_same_transport(&t, &reference.transport);

    // The repeats were taken with the shortest exposure any showing used.
    let frames = e2e::read_timing(&rig.timing());
    let shortest = frames.iter().map(|f| f.exposures_us[0]).min().unwrap();
    let full = frames
        .iter()
        .filter(|f| f.attempt > 0 && f.exposures_us[0] == shortest)
        .count();
    println!(
        "{} frames retaken in process; {full} repeats over the network with every exposure",
        reference.stats.bracket_retakes
    );
    assert!(full > 0);
    // The capture's summary counts them.
    let log = rig.log("coordinator");
    let counted: u64 = log
        .split(" brighter than their planned bracket")
        .next()
        .and_then(|before| before.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count of bracket retakes in the summary: {log}"));
    assert!(counted > 0, "{log}");
}
