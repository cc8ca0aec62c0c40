//! The node agent of the dual photography rig: one per camera host. The
//! networked runtime (QUIC, camera drivers) is the next step of the roadmap; until
//! then the simulated cameras run inside `coordinator demo`.

use clap::Parser;

#[derive(Parser, Debug)]
#[command(
    name = "node-agent",
    version,
    about = "Dual photography rig node agent (networked runtime not built yet)"
)]
struct Cli {}

fn main() {
    let _ = Cli::parse();
    eprintln!(
        "node-agent {}: the networked runtime is not implemented yet; run `coordinator demo`",
        common::VERSION
    );
    std::process::exit(2);
}
