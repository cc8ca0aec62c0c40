//! The GenICam path end to end: a coordinator whose projector is the network
//! display driver, the simulated GigE Vision camera host (Aravis fake cameras,
//! real GVCP/GVSP over UDP on distinct loopback addresses) showing the
//! schedule it receives, and node agents driving those cameras through
//! Aravis. The stored T is held against the simulated scene's ground truth.
#![cfg(feature = "aravis")]

use common::capture::evaluate;
use common::config::{AgentCamera, AgentConfig, DisplayDriver, RigConfig};
use common::relight::Reconstruction;
use common::sim::{SceneKind, SimScene};
use common::store::Store;
use e2e::netns::Guard;
use e2e::{bin, small_rig, wait, Rig};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

const HOST: &str = "gige-host";

/// Two cameras of 48x36 on a 64x48 projector; the projector is the network
/// display driver, watched by the simulated camera host.
fn gige_rig() -> RigConfig {
    let mut cfg = small_rig(2, (64, 48), (48, 36));
    cfg.scene.kind = SceneKind::Plane;
    cfg.capture.bracket.exposures_us = vec![50, 200, 800, 3200];
    cfg.sensor.sensitivity *= 20.0;
    cfg.display.driver = DisplayDriver::Network;
    cfg.display.watchers = vec![HOST.into()];
    // Trigger latency of the fake cameras (up to a 2 ms polling period) and
    // the GVSP transfer: the window has room for both.
    cfg.timing.slack_us = Some(15_000);
    // Lost frames (and, with four tests' cameras polling on 2 cores, missed
    // windows) are retaken: room for a run of bad luck on one frame.
    cfg.timing.max_retakes = 25;
    cfg
}

/// The host's certificate, its config and the agents' configs, camera `i` on
/// `addresses[i]`.
struct Gige {
    rig: Rig,
    host_config: PathBuf,
    agent_configs: Vec<PathBuf>,
}

/// Gives loopback the camera addresses (Aravis binds a fake camera to the
/// interface that holds its address).
fn add_loopback_addresses(addresses: &[&str]) {
    for a in addresses {
        let out = Command::new("ip")
            .args(["addr", "add", &format!("{a}/32"), "dev", "lo"])
            .output()
            .expect("ip addr add");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success() || err.contains("File exists") || err.contains("already assigned"),
            "ip addr add {a}: {err}"
        );
    }
}

fn setup(name: &str, addresses: &[&str], pixel_format: &str, lost: &[f64]) -> Gige {
    setup_with(name, gige_rig(), addresses, pixel_format, lost)
}

fn setup_with(
    name: &str,
    cfg: RigConfig,
    addresses: &[&str],
    pixel_format: &str,
    lost: &[f64],
) -> Gige {
    add_loopback_addresses(addresses);
    let rig = Rig::new(name, cfg);
    e2e::issue_cert(&rig.pki, HOST);
    let p = common::net::RigPki::new(&rig.pki);
    let mut host = format!(
        "name = \"{HOST}\"\ncoordinator = \"{}\"\nca = \"{}\"\ncert = \"{}\"\nkey = \"{}\"\n\
         max_backoff_s = 0.5\ntrigger_frequency_hz = 500\n",
        rig.addr,
        p.ca_cert().display(),
        p.agent_cert(HOST).display(),
        p.agent_key(HOST).display()
    );
    let mut agent_configs = Vec::new();
    for (i, c) in rig.cfg.cameras.iter().enumerate() {
        host += &format!(
            "[[cameras]]\nname = \"{}\"\naddress = \"{}\"\nserial = \"SIM-{}\"\nwidth = {}\nheight = {}\nlost_packet_ratio = {}\n",
            c.name, addresses[i], c.name, c.width, c.height, lost[i]
        );
        let agent = format!("agent-{i}");
        let mut cam = AgentCamera::sim(&c.name, c.width, c.height);
        cam.driver = "aravis".into();
        cam.device = Some(addresses[i].into());
        cam.pixel_format = pixel_format.into();
        cam.frame_timeout_ms = 300;
        let a = AgentConfig {
            name: agent.clone(),
            coordinator: rig.addr.clone(),
            server_name: common::net::COORDINATOR_NAME.into(),
            ca: p.ca_cert(),
            cert: p.agent_cert(&agent),
            key: p.agent_key(&agent),
            cameras: vec![cam],
            max_backoff_s: 0.5,
        };
        let path = rig.dir.path().join(format!("{agent}.toml"));
        std::fs::write(&path, a.to_toml()).unwrap();
        agent_configs.push(path);
    }
    let host_config = rig.dir.path().join("host.toml");
    std::fs::write(&host_config, host).unwrap();
    Gige {
        rig,
        host_config,
        agent_configs,
    }
}

impl Gige {
    fn start_host(&self) -> Child {
        let log = std::fs::File::create(self.rig.dir.path().join("host.log")).unwrap();
        Command::new(bin("sim-gige-host"))
            .arg("--config")
            .arg(&self.host_config)
            .env("RUST_LOG", "info")
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start sim-gige-host")
    }

    /// Host, coordinator and agents; returns the stored T's figures.
    fn capture(&self) -> (common::capture::Evaluation, Vec<e2e::Showing>) {
        // Every process killed when this returns, on a failed assertion too.
        let mut host = Guard(vec![self.start_host()]);
        let mut coordinator = Guard(vec![self.rig.start_coordinator()]);
        let mut agents = Guard(
            self.agent_configs
                .iter()
                .enumerate()
                .map(|(i, c)| self.rig.spawn_agent(&format!("agent-{i}"), c))
                .collect(),
        );
        let status = wait(&mut coordinator.0[0], Duration::from_secs(300));
        let _ = host.0[0].kill();
        let _ = host.0[0].wait();
        let logs = || {
            format!(
                "coordinator: {}\nagent-0: {}\nhost: {}",
                self.rig.log("coordinator"),
                self.rig.log("agent-0"),
                self.rig.log("host")
            )
        };
        assert!(
            status.is_some_and(|s| s.success()),
            "capture failed: {}",
            logs()
        );
        for a in &mut agents.0 {
            assert!(
                wait(a, Duration::from_secs(10)).is_some_and(|s| s.success()),
                "{}",
                logs()
            );
        }
        let store = Store::open(&self.rig.store()).unwrap();
        assert!(store.manifest.complete);
        let t = store.read_transport().unwrap();
        let scene = Arc::new(SimScene::build(self.rig.cfg.scene_params()).unwrap());
        let e = evaluate(&scene, &t, Reconstruction::Bicubic, 8, 9);
        (e, e2e::read_timing(&self.rig.timing()))
    }
}

/// Every exposure of a used showing lies in its display window and came
/// with the camera's timestamp of each frame; returns (showings, retakes).
fn check_timing(frames: &[e2e::Showing]) -> (usize, usize) {
    for f in frames {
        for x in &f.used {
            let (s, e) = (x.start_ns, x.end_ns);
            assert!(
                s >= f.start_ns && e <= f.end_ns,
                "exposure {s}..{e} outside {}..{}",
                f.start_ns,
                f.end_ns
            );
            assert_eq!(x.device_timestamps, f.exposures_us.len());
        }
    }
    let retakes = frames.iter().filter(|f| f.attempt > 0).count();
    (frames.len(), retakes)
}

#[test]
fn two_agents_capture_through_fake_gige_cameras() {
    let g = setup("gige-two", &["127.0.0.2", "127.0.0.3"], "RGB8", &[0.0, 0.0]);
    let (e, timing) = g.capture();
    let (showings, retakes) = check_timing(&timing);
    println!(
        "fake GigE, 2 agents: dual {:.4}, relight {:?}, energy {:.4}; {showings} showings, {retakes} retakes",
        e.dual_rel_rmse, e.relight_rel_rmse_per_camera, e.energy_ratio
    );
    assert!(e.dual_rel_rmse < 0.025, "{e:?}");
    for err in &e.relight_rel_rmse_per_camera {
        assert!(*err < 0.03, "{e:?}");
    }
    assert!((e.energy_ratio - 1.0).abs() < 0.02, "{e:?}");
}

#[test]
fn incomplete_frames_are_captured_again() {
    // Camera 0 drops 1% of its GVSP packets (a 48x36 RGB8 frame is a leader,
    // 4 data packets and a trailer; a bracket 4 frames): about one bracket
    // in five comes back incomplete (a frame Timeout or MissingPackets) and
    // is taken again.
    let g = setup(
        "gige-loss",
        &["127.0.0.4", "127.0.0.5"],
        "RGB8",
        &[0.01, 0.0],
    );
    let (e, timing) = g.capture();
    let (showings, retakes) = check_timing(&timing);
    let log = g.rig.log("agent-0");
    let lost = log.matches("not captured whole").count();
    println!(
        "fake GigE, 1% packet loss on camera 0: dual {:.4}, relight {:?}; {showings} showings, {retakes} retakes, {lost} incomplete brackets",
        e.dual_rel_rmse, e.relight_rel_rmse_per_camera
    );
    assert!(lost > 0, "no frame was lost: {log}");
    assert!(
        retakes >= lost,
        "{retakes} retakes for {lost} lost brackets"
    );
    // The loss is camera 0's: agent 1's camera, on a lossless link, loses a
    // bracket only when the 2-core machine starves its host or socket (seen
    // once in a few runs of this file's tests side by side: 1 against 126).
    let lost1 = g.rig.log("agent-1").matches("not captured whole").count();
    assert!(
        lost1 * 20 <= lost,
        "agent 1 lost {lost1} brackets without injected loss, agent 0 {lost}"
    );
    // Nothing of a lost bracket was used: the result is as good as without loss.
    assert!(e.dual_rel_rmse < 0.025, "{e:?}");
    for err in &e.relight_rel_rmse_per_camera {
        assert!(*err < 0.03, "{e:?}");
    }
}

#[test]
fn arv_tool_lists_and_reads_the_simulated_cameras() {
    let g = setup(
        "gige-arv-tool",
        &["127.0.0.6", "127.0.0.7"],
        "RGB8",
        &[0.0, 0.0],
    );
    // No coordinator: the host's cameras are up while it waits for one
    // (killed when the test ends, on a failed assertion too).
    let _host = Guard(vec![g.start_host()]);
    let t = std::time::Instant::now();
    let list = loop {
        let out = Command::new("arv-tool-0.8").output().expect("arv-tool-0.8");
        let s = String::from_utf8_lossy(&out.stdout).into_owned();
        // Discovery answers come in any order, other tests' cameras among them.
        let both = s.contains("(127.0.0.6)") && s.contains("(127.0.0.7)");
        if both || t.elapsed() > Duration::from_secs(10) {
            break s;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert!(list.contains("Aravis-Fake-SIM-cam0 (127.0.0.6)"), "{list}");
    assert!(list.contains("Aravis-Fake-SIM-cam1 (127.0.0.7)"), "{list}");
    let out = Command::new("arv-tool-0.8")
        .args([
            "-a",
            "127.0.0.6",
            "control",
            "SensorWidth",
            "SensorHeight",
            "Width",
            "Height",
        ])
        .output()
        .unwrap();
    let values = String::from_utf8_lossy(&out.stdout).into_owned();
    let (w, h) = (g.rig.cfg.cameras[0].width, g.rig.cfg.cameras[0].height);
    for (f, v) in [
        ("SensorWidth", w),
        ("SensorHeight", h),
        ("Width", w),
        ("Height", h),
    ] {
        assert!(values.contains(&format!("{f} = {v}")), "{f}: {values}");
    }
    let features = Command::new("arv-tool-0.8")
        .args(["-a", "127.0.0.7", "features"])
        .output()
        .unwrap();
    let features = String::from_utf8_lossy(&features.stdout).into_owned();
    for f in [
        "'PixelFormat'",
        "'ExposureTimeAbs'",
        "'TriggerSoftware'",
        "'RGB8'",
        "'Mono16'",
    ] {
        assert!(features.contains(f), "{f} missing: {features}");
    }
    // And the agent's own listing sees them.
    let out = Command::new(bin("node-agent"))
        .args(["list-cameras", "--address", "127.0.0.6"])
        .output()
        .unwrap();
    let own = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        own.contains("127.0.0.7") && own.contains("serial SIM-cam0"),
        "{own}"
    );
    assert!(own.contains(&format!("sensor {w}x{h}")), "{own}");
}

#[test]
fn a_mirror_array_on_one_gige_camera_gives_sixteen_stored_cameras() {
    add_loopback_addresses(&["127.0.0.8"]);
    let mut cfg = gige_rig();
    // One sensor of 96x72 behind a 4x4 mirror array: 16 views of 24x18.
    cfg.set_cameras(1, 96, 72);
    cfg.cameras[0].subviews = Some(common::config::Subviews { cols: 4, rows: 4 });
    cfg.agents.clear();
    let g = setup_with("gige-mirror", cfg, &["127.0.0.8"], "RGB8", &[0.0]);
    let (e, timing) = g.capture();
    check_timing(&timing);
    let store = Store::open(&g.rig.store()).unwrap();
    assert_eq!(store.manifest.cameras.len(), 16);
    println!(
        "fake GigE mirror array: dual {:.4}, relight per view {:?}",
        e.dual_rel_rmse, e.relight_rel_rmse_per_camera
    );
    assert_eq!(e.relight_rel_rmse_per_camera.len(), 16);
    assert!(e.dual_rel_rmse < 0.05, "{e:?}");
    for err in &e.relight_rel_rmse_per_camera {
        assert!(*err < 0.03, "{e:?}");
    }
}
