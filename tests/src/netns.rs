//! Separate hosts for fault tests: each host a network namespace of its own,
//! joined by veth pairs to a bridge in a switch namespace, all made by the
//! test and removed when it ends (also on failure). Hosts are `10.0.0.1`,
//! `10.0.0.2`, ... in the order given; the subnet exists only inside the
//! namespaces, so tests running at once do not collide.
//!
//! Faults (see docs/reliability.md): random loss with nftables' `numgen`
//! (the kernel here has no netem), partitions by dropping everything on a
//! host's interface, delay and jitter with the `udp-relay` binary.

use std::process::Command;

/// Whether namespaces can be made here (root, `ip` and `nft` present); the
/// reason if not.
pub fn available() -> Result<(), String> {
    let uid = Command::new("id")
        .arg("-u")
        .output()
        .map_err(|e| e.to_string())?;
    if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
        return Err("network namespaces need root".into());
    }
    for tool in ["ip", "nft"] {
        let ok = Command::new("sh")
            .args(["-c", &format!("command -v {tool}")])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if !ok {
            return Err(format!("`{tool}` is not installed (iproute2, nftables)"));
        }
    }
    Ok(())
}

fn sh(args: &[&str]) {
    let out = Command::new(args[0])
        .args(&args[1..])
        .output()
        .unwrap_or_else(|e| panic!("{}: {e}", args.join(" ")));
    assert!(
        out.status.success(),
        "{}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Hosts in namespaces on one bridge.
pub struct Net {
    prefix: String,
    hosts: Vec<String>,
}

impl Net {
    /// Makes a namespace per host (and the switch's), addresses and links up.
    pub fn new(tag: &str, hosts: &[&str]) -> Net {
        let prefix = format!("dp{}-{tag}", std::process::id());
        let net = Net {
            prefix,
            hosts: hosts.iter().map(|h| h.to_string()).collect(),
        };
        let sw = net.ns("switch");
        // Left over from a crashed run of the same pid: start clean.
        for h in hosts.iter().chain(std::iter::once(&"switch")) {
            let _ = Command::new("ip")
                .args(["netns", "del", &net.ns(h)])
                .output();
        }
        sh(&["ip", "netns", "add", &sw]);
        sh(&["ip", "-n", &sw, "link", "add", "br0", "type", "bridge"]);
        sh(&["ip", "-n", &sw, "link", "set", "br0", "up"]);
        for (i, h) in hosts.iter().enumerate() {
            let ns = net.ns(h);
            let port = format!("p{i}");
            sh(&["ip", "netns", "add", &ns]);
            sh(&[
                "ip", "-n", &sw, "link", "add", &port, "type", "veth", "peer", "name", "eth0",
                "netns", &ns,
            ]);
            sh(&["ip", "-n", &sw, "link", "set", &port, "master", "br0"]);
            sh(&["ip", "-n", &sw, "link", "set", &port, "up"]);
            let addr = format!("{}/24", net.ip_of(i));
            sh(&["ip", "-n", &ns, "addr", "add", &addr, "dev", "eth0"]);
            sh(&["ip", "-n", &ns, "link", "set", "eth0", "up"]);
            sh(&["ip", "-n", &ns, "link", "set", "lo", "up"]);
            // The fault table: chains on eth0 only (local traffic untouched).
            for rule in [
                "add table inet faults",
                "add chain inet faults input { type filter hook input priority 0; }",
                "add chain inet faults output { type filter hook output priority 0; }",
            ] {
                sh(&["ip", "netns", "exec", &ns, "nft", rule]);
            }
        }
        net
    }

    /// The namespace of `host`.
    pub fn ns(&self, host: &str) -> String {
        format!("{}-{host}", self.prefix)
    }

    fn index(&self, host: &str) -> usize {
        self.hosts
            .iter()
            .position(|h| h == host)
            .unwrap_or_else(|| panic!("no host {host} in {:?}", self.hosts))
    }

    fn ip_of(&self, i: usize) -> String {
        format!("10.0.0.{}", i + 1)
    }

    /// The address of `host`.
    pub fn ip(&self, host: &str) -> String {
        self.ip_of(self.index(host))
    }

    /// `program` to run on `host`.
    pub fn command(&self, host: &str, program: &std::path::Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", &self.ns(host)]).arg(program);
        c
    }

    fn nft(&self, host: &str, rule: &str) {
        sh(&["ip", "netns", "exec", &self.ns(host), "nft", rule]);
    }

    /// Drops `percent` % of the packets `host` receives on its link, at random.
    pub fn loss(&self, host: &str, percent: u32) {
        self.nft(
            host,
            &format!(
                "add rule inet faults input iifname eth0 numgen random mod 100 < {percent} drop"
            ),
        );
    }

    /// Cuts `host` off: everything in or out of its link is dropped, silently.
    pub fn cut(&self, host: &str) {
        self.nft(host, "add rule inet faults input iifname eth0 drop");
        self.nft(host, "add rule inet faults output oifname eth0 drop");
    }

    /// Removes every fault rule of `host`.
    pub fn heal(&self, host: &str) {
        self.nft(host, "flush chain inet faults input");
        self.nft(host, "flush chain inet faults output");
    }
}

impl Drop for Net {
    fn drop(&mut self) {
        for h in self.hosts.iter().map(String::as_str).chain(["switch"]) {
            let _ = Command::new("ip")
                .args(["netns", "del", &self.ns(h)])
                .output();
        }
    }
}

/// Processes killed when the test ends, also on failure (a process left in
/// a namespace keeps it alive).
#[derive(Default)]
pub struct Guard(pub Vec<std::process::Child>);

impl Drop for Guard {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
