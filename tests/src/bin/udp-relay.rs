//! A UDP relay for fault tests: what `tc netem` would do, in user space (this
//! kernel has no netem). Datagrams from the client (the first and latest
//! sender on `--listen`) go to `--upstream` and the answers back, each delayed
//! by `--delay-ms` +- `--jitter-ms` (uniform, seeded: reorders when the jitter
//! exceeds the gap between datagrams) and dropped with probability `--loss`.
//!
//! ```text
//! udp-relay --listen 10.0.0.1:5000 --upstream 10.0.0.1:4433 --delay-ms 50 --jitter-ms 20 --seed 7
//! ```
//! It prints `relaying LISTEN -> UPSTREAM` once both sockets are bound and runs
//! until killed.

use std::collections::BinaryHeap;
use std::net::{SocketAddr, UdpSocket};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

struct Rules {
    delay: Duration,
    jitter: Duration,
    loss: f64,
}

/// xorshift64*: seeded, no dependency.
struct Rng(u64);
impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// A datagram due at `due`, to `to` (None: the client, looked up when sent).
struct Due {
    due: Instant,
    seq: u64,
    to: Option<SocketAddr>,
    bytes: Vec<u8>,
}
impl PartialEq for Due {
    fn eq(&self, o: &Self) -> bool {
        (self.due, self.seq) == (o.due, o.seq)
    }
}
impl Eq for Due {}
impl PartialOrd for Due {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Due {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        // A min-heap on (due, seq).
        (o.due, o.seq).cmp(&(self.due, self.seq))
    }
}

/// Receives on `from`, delays, sends on `out`.
fn direction(
    from: UdpSocket,
    out: UdpSocket,
    to: Option<SocketAddr>,
    client: Arc<Mutex<Option<SocketAddr>>>,
    learn_client: bool,
    rules: Arc<Rules>,
    seed: u64,
) {
    let (tx, rx) = mpsc::channel::<Due>();
    let sender_client = client.clone();
    std::thread::spawn(move || {
        let mut heap = BinaryHeap::new();
        loop {
            let wait = heap
                .peek()
                .map(|d: &Due| d.due.saturating_duration_since(Instant::now()));
            let got = match wait {
                Some(w) => rx.recv_timeout(w),
                None => rx.recv().map_err(|_| mpsc::RecvTimeoutError::Disconnected),
            };
            match got {
                Ok(d) => heap.push(d),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => return,
            }
            while heap.peek().is_some_and(|d| d.due <= Instant::now()) {
                let d = heap.pop().unwrap();
                let dest = d.to.or(*sender_client.lock().unwrap());
                if let Some(dest) = dest {
                    let _ = out.send_to(&d.bytes, dest);
                }
            }
        }
    });
    let mut rng = Rng(seed | 1);
    let mut buf = vec![0u8; 65536];
    let mut seq = 0u64;
    loop {
        let Ok((n, src)) = from.recv_from(&mut buf) else {
            continue;
        };
        if learn_client {
            *client.lock().unwrap() = Some(src);
        }
        if rng.unit() < rules.loss {
            continue;
        }
        let spread = rules.jitter.as_secs_f64() * (2.0 * rng.unit() - 1.0);
        let delay = (rules.delay.as_secs_f64() + spread).max(0.0);
        seq += 1;
        let d = Due {
            due: Instant::now() + Duration::from_secs_f64(delay),
            seq,
            to,
            bytes: buf[..n].to_vec(),
        };
        if tx.send(d).is_err() {
            return;
        }
    }
}

fn main() {
    let mut listen = None;
    let mut upstream = None;
    let (mut delay_ms, mut jitter_ms, mut loss, mut seed) = (0.0f64, 0.0f64, 0.0f64, 1u64);
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut v = || args.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            "--listen" => listen = Some(v().parse::<SocketAddr>().expect("--listen IP:PORT")),
            "--upstream" => upstream = Some(v().parse::<SocketAddr>().expect("--upstream IP:PORT")),
            "--delay-ms" => delay_ms = v().parse().expect("--delay-ms"),
            "--jitter-ms" => jitter_ms = v().parse().expect("--jitter-ms"),
            "--loss" => loss = v().parse().expect("--loss (0..1)"),
            "--seed" => seed = v().parse().expect("--seed"),
            _ => {
                eprintln!("usage: udp-relay --listen A --upstream B [--delay-ms D] [--jitter-ms J] [--loss P] [--seed S]");
                std::process::exit(2);
            }
        }
    }
    let (Some(listen), Some(upstream)) = (listen, upstream) else {
        eprintln!("udp-relay: --listen and --upstream are required");
        std::process::exit(2);
    };
    let rules = Arc::new(Rules {
        delay: Duration::from_secs_f64(delay_ms / 1000.0),
        jitter: Duration::from_secs_f64(jitter_ms / 1000.0),
        loss,
    });
    let front = UdpSocket::bind(listen).unwrap_or_else(|e| panic!("binding {listen}: {e}"));
    let bind_any: SocketAddr = if upstream.is_ipv4() {
        "0.0.0.0:0".parse().unwrap()
    } else {
        "[::]:0".parse().unwrap()
    };
    let back = UdpSocket::bind(bind_any).expect("binding the upstream socket");
    let client = Arc::new(Mutex::new(None));
    {
        let (f, b, c, r) = (
            front.try_clone().unwrap(),
            back.try_clone().unwrap(),
            client.clone(),
            rules.clone(),
        );
        // Answers: upstream -> client.
        std::thread::spawn(move || direction(b, f, None, c, false, r, seed ^ 0x9e37_79b9));
    }
    println!("relaying {listen} -> {upstream}");
    direction(front, back, Some(upstream), client, true, rules, seed);
}
