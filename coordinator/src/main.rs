//! The coordinator of the dual photography rig: drives the projector, plans the
//! patterns, admits the node agents over QUIC (mutual TLS), merges the cameras'
//! transport into the store and relights it.

mod bench;
mod demo;
mod progress;
mod projector;
mod relight_cmd;
mod rig;
mod serve;
mod session;
mod slack;

use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(name = "coordinator", version, about = "Dual photography rig coordinator", long_about = None)]
struct Cli {
    /// Logs as JSON lines (to stderr).
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Capture the built-in simulated rig (a coordinator and one node-agent
    /// process per camera on loopback) and write images and report.json.
    ///
    /// Examples:
    ///   coordinator demo --out out/demo
    ///   coordinator demo --scene diffuse-box --scheme all --projector 64x48 --camera 64x48
    ///   coordinator demo --transport cam0.npy --projector 32x24 --camera 16x12
    Demo(demo::DemoArgs),
    /// Show patterns on the rig's projector window (`display.window`), one per
    /// line read from stdin, to aim, focus and check the projector. A line is
    /// `flood`, `dark`, or a pattern as JSON (docs/protocol.md), e.g.
    /// `{"blocks":{"grid":{"quad":{"level":2}},"ids":[0,5]}}`. After each one it
    /// prints `presented <unix ns>`.
    ///
    /// Examples:
    ///   echo flood | coordinator project --config rig.toml --hold-s 30
    ///   coordinator project --config rig.toml --x-display :1
    Project {
        /// The rig config (its projector size and display.window).
        #[arg(long)]
        config: std::path::PathBuf,
        /// X display, overriding display.window.x_display.
        #[arg(long)]
        x_display: Option<String>,
        /// Keep the last pattern on screen this long after stdin ends.
        #[arg(long, default_value_t = 0.0)]
        hold_s: f64,
    },
    /// Relight a captured store: dual images (floodlight or a 4D light field),
    /// primal relighting of a camera's view.
    ///
    /// Examples:
    ///   coordinator relight out/demo/store --out dual.png
    ///   coordinator relight out/demo/store --cameras 0,2 --out dual02.exr
    ///   coordinator relight out/demo/store --light-field configs/light-beam-sweep.toml --out beam.png
    ///   coordinator relight out/demo/store --primal 0 --pattern stripes.png --out relit.png
    Relight(relight_cmd::RelightArgs),
    /// Serve a local web page for interactive relighting of a store: the dual
    /// image under a beam, point light, floodlight or matte in any camera (the
    /// virtual projectors), each camera's primal view under a projector spot or
    /// matte, exposure and tone mapping. Open the printed address in a browser.
    ///
    /// Examples:
    ///   coordinator serve out/demo/store
    ///   coordinator serve captures/scene1 --listen 127.0.0.1:9000
    Serve(serve::ServeArgs),
    /// Export one camera's full-resolution T for scipy (load_npz).
    ///
    /// Example:
    ///   coordinator export out/demo/store --camera 0 --format npz --out cam0.npz
    Export(relight_cmd::ExportArgs),
    /// Measure the rig: frames per scheme, planner, agent per frame, column
    /// codec, orchestration overhead, relighting; prints a table, writes bench.json.
    ///
    /// Examples:
    ///   coordinator bench --out out/bench
    ///   coordinator bench --only codec,planner
    ///   coordinator bench --only frames --projector 1024x768 --camera 640x480
    Bench(bench::BenchArgs),
    /// The rig's certificate authority.
    #[command(subcommand)]
    Rig(rig::RigCommand),
    /// Run a capture: wait for the agents the rig config lists, capture, store.
    ///
    /// Examples:
    ///   coordinator capture --config rig.toml --store captures/scene1
    ///   coordinator capture --resume captures/scene1     # after a crash
    ///   coordinator capture --config rig-pose2.toml --append captures/scene1
    Capture {
        /// The rig config (a resumed capture uses the store's own by default).
        #[arg(long)]
        config: Option<PathBuf>,
        /// The store directory to create.
        #[arg(long, required_unless_present_any = ["resume", "append"], conflicts_with_all = ["resume", "append"])]
        store: Option<PathBuf>,
        /// Continue the interrupted capture in this store from its last complete level.
        #[arg(long, conflicts_with = "append")]
        resume: Option<PathBuf>,
        /// Add this rig's cameras to a complete store with the same projector (a
        /// camera moved to a new pose, as on the paper's gantry).
        #[arg(long, requires = "config")]
        append: Option<PathBuf>,
        /// Where to write the per-frame timing (JSON).
        #[arg(long)]
        timing: Option<PathBuf>,
    },
    /// Continue an interrupted capture from its last complete level (the same
    /// as `capture --resume STORE`). Agents reconnect by themselves.
    ///
    /// Examples:
    ///   coordinator resume captures/scene1
    ///   coordinator resume captures/scene1 --config rig.toml   # e.g. new agent addresses
    Resume {
        /// The store of the interrupted capture.
        store: PathBuf,
        /// The rig config; the store's own by default.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Where to write the per-frame timing (JSON).
        #[arg(long)]
        timing: Option<PathBuf>,
    },
}

fn main() {
    let cli = Cli::parse();
    common::logging::init(cli.log_json);
    let result = match cli.command {
        Command::Demo(args) => demo::run(args),
        Command::Project {
            config,
            x_display,
            hold_s,
        } => projector::project(&config, x_display, hold_s),
        Command::Bench(args) => bench::run(args),
        Command::Rig(cmd) => rig::run(cmd),
        Command::Relight(a) => relight_cmd::relight(a),
        Command::Export(a) => relight_cmd::export(a),
        Command::Serve(a) => serve::serve(a),
        Command::Capture {
            config,
            store,
            resume,
            append,
            timing,
        } => {
            use session::StoreMode;
            let (dir, mode) = match (store, resume, append) {
                (Some(s), _, _) => (s, StoreMode::Create),
                (_, Some(s), _) => (s, StoreMode::Resume),
                (_, _, Some(s)) => (s, StoreMode::Append),
                _ => unreachable!("clap requires one"),
            };
            rig::capture(config.as_deref(), &dir, mode, timing.as_deref())
        }
        Command::Resume {
            store,
            config,
            timing,
        } => rig::capture(
            config.as_deref(),
            &store,
            session::StoreMode::Resume,
            timing.as_deref(),
        ),
    };
    if let Err(e) = result {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
