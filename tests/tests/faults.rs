//! Faults across separate hosts: the coordinator and every agent in a network
//! namespace of its own (`e2e::netns`), with partitions, random loss and a
//! delaying relay between them; a disk that fills under the store. Every test
//! holds the captured T against the in-process capture of the same seed (the
//! undisturbed capture: the networked one equals it, see `runtime.rs`).
//!
//! These need root (namespaces, nftables, tmpfs); without it they say so and
//! pass without running. `.ci/run` runs them as root. Alone:
//! `cargo test --release -p e2e --test faults -- --nocapture --test-threads 1`.
//! What they show is written up in docs/reliability.md.

use common::config::RigConfig;
use common::store::Store;
use e2e::netns::{self, Guard, Net};
use e2e::{assert_stored_t_is_undisturbed, bin, real_time_rig, wait, wait_for_levels, Rig};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// None (and why, printed) where namespaces cannot be made.
fn can_run(test: &str) -> bool {
    match netns::available() {
        Ok(()) => true,
        Err(why) => {
            eprintln!("{test}: skipped: {why}");
            false
        }
    }
}

/// A rig on hosts of their own: "coordinator" at 10.0.0.1, "agent-i" at
/// 10.0.0.(i+2).
fn on_hosts(tag: &str, cfg: RigConfig) -> (Net, Rig) {
    let agents = cfg.views().len();
    let mut names = vec!["coordinator".to_string()];
    names.extend((0..agents).map(|i| format!("agent-{i}")));
    let refs: Vec<&str> = names.iter().map(String::as_str).collect();
    let net = Net::new(tag, &refs);
    let mut rig = Rig::new_at(tag, cfg, &format!("{}:4433", net.ip("coordinator")));
    for n in &names {
        rig.netns.insert(n.clone(), net.ns(n));
    }
    (net, rig)
}

/// The wall time the coordinator reported for its capture.
fn capture_wall_s(log: &str) -> f64 {
    log.lines()
        .rev()
        .find_map(|l| {
            let l = l.strip_prefix("captured ")?;
            let s = l.split(" in ").nth(1)?;
            s.split(' ').next()?.parse().ok()
        })
        .unwrap_or_else(|| panic!("no capture summary in:\n{log}"))
}

/// A longer capture than the runtime tests': faults land mid-level.
fn fault_rig() -> RigConfig {
    let mut cfg = real_time_rig(2);
    cfg.capture.bracket.exposures_us = vec![200, 800, 3200, 12800];
    cfg.sensor.sensitivity /= 4.0;
    cfg
}

#[test]
fn an_agent_killed_mid_level_on_its_host_rejoins_when_restarted() {
    if !can_run("agent killed") {
        return;
    }
    let (_net, rig) = on_hosts("kill", fault_rig());
    let mut procs = Guard::default();
    procs.0.push(rig.start_coordinator());
    procs.0.push(rig.start_agent("agent-0"));
    procs.0.push(rig.start_agent("agent-1"));
    wait_for_levels(&rig, &mut procs.0[0], 3, Duration::from_millis(60));
    procs.0[2].kill().unwrap();
    procs.0[2].wait().unwrap();
    let killed = Instant::now();
    procs.0[2] = rig.start_agent("agent-1");
    let s = wait(&mut procs.0[0], Duration::from_secs(120));
    let log = rig.log("coordinator");
    assert!(s.is_some_and(|s| s.success()), "{log}");
    let line = log
        .lines()
        .find(|l| l.contains("rejoined after"))
        .unwrap_or_else(|| panic!("no rejoin in:\n{log}"));
    println!(
        "killed and restarted at once: {line}; capture done {:?} after the kill",
        killed.elapsed()
    );
    assert_stored_t_is_undisturbed(&rig);
}

#[test]
fn an_agent_cut_off_for_10_s_pauses_the_schedule_and_the_capture_resumes_when_it_returns() {
    if !can_run("partition") {
        return;
    }
    let (net, rig) = on_hosts("cut", fault_rig());
    let mut procs = Guard::default();
    procs.0.push(rig.start_coordinator());
    procs.0.push(rig.start_agent("agent-0"));
    // A deployed agent: reconnects by itself when its connection dies.
    procs.0.push(rig.start_persistent_agent("agent-1"));
    wait_for_levels(&rig, &mut procs.0[0], 3, Duration::from_millis(60));
    net.cut("agent-1");
    // In effect once the rules are in (two `nft` runs, which on a loaded
    // 2-core CI host took long enough that frames scheduled while they ran
    // started 0.5 s after the clock had been read before them).
    let cut_ns = common::net::now_ns();
    std::thread::sleep(Duration::from_secs(10));
    let heal_ns = common::net::now_ns();
    net.heal("agent-1");
    let s = wait(&mut procs.0[0], Duration::from_secs(120));
    let log = rig.log("coordinator");
    assert!(
        s.is_some_and(|s| s.success()),
        "{log}\n{}",
        rig.log("agent-1")
    );
    let line = log
        .lines()
        .find(|l| l.contains("rejoined after"))
        .unwrap_or_else(|| panic!("no rejoin in:\n{log}"));
    assert!(
        line.starts_with("agent agent-1 was lost during level"),
        "{line}"
    );

    // Paused: no new frame from shortly after the cut until the agent was
    // back (the frames in flight at the cut were shown before it), and none
    // for agent-1; only agent-0's retakes (`shown_in_pause`).
    let frames = e2e::read_timing(&rig.timing());
    let (during, breaches) = e2e::shown_in_pause(&frames, cut_ns + 500_000_000, heal_ns, "agent-0");
    let described: Vec<String> = breaches.iter().map(|f| f.describe(cut_ns)).collect();
    assert!(
        breaches.is_empty(),
        "{} frames shown while agent-1 was cut off (times from the cut): {described:?}",
        breaches.len()
    );
    let retaken = during.len();
    let first_after = frames
        .iter()
        .filter(|f| f.start_ns >= heal_ns)
        .map(|f| f.start_ns)
        .min()
        .expect("frames after the partition");
    let replayed = frames
        .iter()
        .filter(|f| f.start_ns >= heal_ns && f.used.iter().all(|u| u.agent == "agent-1"))
        .count();
    println!(
        "cut off 10 s: {line}; {retaken} retakes for agent-0 while cut off; first frame {:.2} s after the link came back; {replayed} showings for agent-1 alone",
        (first_after - heal_ns) as f64 * 1e-9
    );
    assert_stored_t_is_undisturbed(&rig);
}

/// One relay per agent on the coordinator's host: every link delays 50 +- 20
/// ms each way; every host drops 5 % of what it receives.
#[test]
fn five_percent_loss_and_50_ms_jittered_delay_on_every_link_cost_time_not_correctness() {
    if !can_run("loss and delay") {
        return;
    }
    let mut cfg = fault_rig();
    // Schedules must reach the agents before their display starts: the lead
    // covers the one-way delay, the pipeline the round trip.
    cfg.timing.schedule_lead_us = 150_000;
    cfg.timing.pipeline_depth = 8;
    let (net, clean) = on_hosts("lossy", cfg);
    let mut faulty = Rig::new_at("lossy-f", clean.cfg.clone(), &clean.addr);
    faulty.netns = clean.netns.clone();
    let relays: Vec<(String, String)> = (0..2)
        .map(|i| {
            let listen = format!("{}:{}", net.ip("coordinator"), 5000 + i);
            faulty.dial.insert(format!("agent-{i}"), listen.clone());
            (format!("agent-{i}"), listen)
        })
        .collect();
    let mut wall = Vec::new();
    for (faulty, rig) in [(false, &clean), (true, &faulty)] {
        let mut procs = Guard::default();
        if faulty {
            for h in ["coordinator", "agent-0", "agent-1"] {
                net.loss(h, 5);
            }
            for (i, (_, listen)) in relays.iter().enumerate() {
                let mut relay = net.command("coordinator", &bin("udp-relay"));
                relay
                    .args(["--listen", listen, "--upstream", &clean.addr])
                    .args(["--delay-ms", "50", "--jitter-ms", "20"])
                    .args(["--seed", &(i + 1).to_string()])
                    .stdout(Stdio::null());
                procs.0.push(relay.spawn().unwrap());
            }
            std::thread::sleep(Duration::from_millis(200));
        }
        let mut coordinator = rig.start_coordinator();
        procs.0.push(rig.start_agent("agent-0"));
        procs.0.push(rig.start_agent("agent-1"));
        let s = wait(&mut coordinator, Duration::from_secs(300));
        let log = rig.log("coordinator");
        assert!(s.is_some_and(|s| s.success()), "{log}");
        wall.push(capture_wall_s(&log));
        let repeats = e2e::read_timing(&rig.timing())
            .iter()
            .filter(|f| f.attempt > 0)
            .count();
        println!(
            "{}: {:.2} s, {repeats} showings retaken",
            if faulty {
                "5% loss, 50+-20 ms"
            } else {
                "clean links"
            },
            wall.last().unwrap()
        );
        assert_stored_t_is_undisturbed(rig);
    }
    println!(
        "wall time with loss and delay: {:.2}x the clean links' ({:.2} s vs {:.2} s)",
        wall[1] / wall[0],
        wall[1],
        wall[0]
    );
}

#[test]
fn the_coordinator_killed_on_its_host_and_resumed_is_rejoined_by_the_agents() {
    if !can_run("coordinator killed") {
        return;
    }
    let (_net, rig) = on_hosts("resume", fault_rig());
    let mut procs = Guard::default();
    procs.0.push(rig.start_persistent_agent("agent-0"));
    procs.0.push(rig.start_persistent_agent("agent-1"));
    let mut coordinator = rig.start_coordinator();
    wait_for_levels(&rig, &mut coordinator, 3, Duration::from_millis(60));
    let acknowledged: Vec<usize> = Store::open(&rig.store())
        .unwrap()
        .manifest
        .cameras
        .iter()
        .map(|c| c.levels.len())
        .collect();
    coordinator.kill().unwrap();
    coordinator.wait().unwrap();
    let killed = Instant::now();
    let mut coordinator = rig.resume_coordinator();
    let s = wait(&mut coordinator, Duration::from_secs(120));
    let log = rig.log("coordinator");
    assert!(s.is_some_and(|s| s.success()), "{log}");
    assert!(log.contains("resuming after level"), "{log}");
    println!(
        "coordinator killed after {acknowledged:?} stored levels; resumed capture done {:?} later",
        killed.elapsed()
    );
    assert_stored_t_is_undisturbed(&rig);
}

/// A store on a small tmpfs: the disk fills during a level write.
#[test]
fn a_disk_that_fills_stops_the_capture_clearly_and_the_store_resumes_once_there_is_room() {
    if !can_run("disk full") {
        return;
    }
    let cfg = fault_rig();
    // How big the whole store gets, from an undisturbed capture.
    let full = Rig::new("disk-ref", cfg.clone());
    let mut procs = Guard::default();
    let mut c = full.start_coordinator();
    procs.0.push(full.start_agent("agent-0"));
    procs.0.push(full.start_agent("agent-1"));
    assert!(wait(&mut c, Duration::from_secs(120)).is_some_and(|s| s.success()));
    let du = Command::new("du")
        .args(["-sk"])
        .arg(full.store())
        .output()
        .unwrap();
    let kb: u64 = String::from_utf8_lossy(&du.stdout)
        .split_whitespace()
        .next()
        .unwrap()
        .parse()
        .unwrap();

    let rig = Rig::new("disk", cfg);
    let store = rig.store();
    std::fs::create_dir_all(&store).unwrap();
    let size = format!("size={}k", (kb / 2).max(64));
    let mount = |opts: &str| {
        let s = Command::new("mount")
            .args(["-t", "tmpfs", "-o", opts, "dp-store"])
            .arg(&store)
            .status()
            .unwrap();
        assert!(s.success(), "mount {opts}");
    };
    mount(&size);
    struct Unmount(std::path::PathBuf);
    impl Drop for Unmount {
        fn drop(&mut self) {
            let _ = Command::new("umount").arg(&self.0).status();
        }
    }
    let _unmount = Unmount(store.clone());
    let mut c = rig.start_coordinator();
    procs.0.push(rig.start_agent("agent-0"));
    procs.0.push(rig.start_agent("agent-1"));
    let s = wait(&mut c, Duration::from_secs(120)).expect("the coordinator hangs");
    let log = rig.log("coordinator");
    assert!(!s.success(), "the capture fitted in {size}: {log}");
    assert!(
        log.contains("No space left on device") && log.contains(&*store.to_string_lossy()),
        "{log}"
    );
    println!(
        "store of {kb} KB on a {size} tmpfs: {}",
        log.lines().rev().find(|l| l.contains("No space")).unwrap()
    );
    // Intact: what was acknowledged reads back.
    let stored = Store::open(&store).unwrap();
    assert!(!stored.manifest.complete);
    let levels = stored.manifest.progress.len();
    stored.read_transport().unwrap();
    // Room again (the operator frees space): the capture resumes and ends
    // with the undisturbed T.
    let s = Command::new("mount")
        .args(["-o", "remount,size=256m"])
        .arg(&store)
        .status()
        .unwrap();
    assert!(s.success());
    let mut c = rig.resume_coordinator();
    procs.0.push(rig.start_agent("agent-0"));
    procs.0.push(rig.start_agent("agent-1"));
    let s = wait(&mut c, Duration::from_secs(120));
    assert!(s.is_some_and(|s| s.success()), "{}", rig.log("coordinator"));
    println!("resumed after {levels} stored progress entries");
    assert_stored_t_is_undisturbed(&rig);
}
