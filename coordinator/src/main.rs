//! The coordinator of the dual photography rig: drives the projector, plans the
//! patterns, merges the cameras' transport and relights it.

mod demo;

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(name = "coordinator", version, about = "Dual photography rig coordinator", long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Capture the built-in simulated rig and write images and report.json.
    ///
    /// Examples:
    ///   coordinator demo --out out/demo
    ///   coordinator demo --scene diffuse-box --scheme all --projector 64x48 --camera 64x48
    ///   coordinator demo --transport cam0.npy --projector 32x24 --camera 16x12
    Demo(demo::DemoArgs),
}

fn main() {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
