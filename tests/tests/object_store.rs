//! The store on S3-compatible object storage (`--features s3`): a capture into a
//! local moto server (from PyPI, started here), relit from it.
#![cfg(feature = "s3")]

use common::io::read_npy_f32;
use common::relight::rel_rmse;
use common::sim::{SceneKind, SimScene};
use common::store::Store;
use e2e::{bin, python_with, run_ok, small_rig, venv, wait, Rig};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ENV: [(&str, &str); 4] = [
    ("AWS_ALLOW_HTTP", "true"),
    ("AWS_ACCESS_KEY_ID", "test"),
    ("AWS_SECRET_ACCESS_KEY", "test"),
    ("AWS_DEFAULT_REGION", "us-east-1"),
];

#[test]
fn a_capture_into_object_storage_is_relit_from_it() {
    let py = python_with(&[("moto", "moto[server]"), ("boto3", "boto3")]);
    let port = {
        // moto speaks TCP; any free port will do.
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap().port()
    };
    let endpoint = format!("http://127.0.0.1:{port}");
    let mut moto = Command::new(venv().join("bin").join("moto_server"))
        .args(["-H", "127.0.0.1", "-p", &port.to_string()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start moto_server");
    let t = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "moto_server did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    run_ok(Command::new(&py).args([
        "-c",
        &format!(
            "import boto3; boto3.client('s3', endpoint_url='{endpoint}', aws_access_key_id='test', \
             aws_secret_access_key='test', region_name='us-east-1').create_bucket(Bucket='rig')"
        ),
    ]));

    let mut cfg = small_rig(2, (32, 24), (24, 18));
    cfg.scene.kind = SceneKind::Plane;
    let rig = Rig::new("s3", cfg);
    let url = "s3://rig/captures/plane";
    let log = std::fs::File::create(rig.dir.path().join("coordinator.log")).unwrap();
    let mut c = Command::new(bin("coordinator"));
    c.arg("capture")
        .arg("--config")
        .arg(&rig.config_path)
        .args(["--store", url])
        .env("AWS_ENDPOINT", &endpoint)
        .envs(ENV)
        .stderr(log);
    let mut coordinator = c.spawn().unwrap();
    let mut agents: Vec<_> = (0..2)
        .map(|i| rig.start_agent(&format!("agent-{i}")))
        .collect();
    let s = wait(&mut coordinator, Duration::from_secs(90));
    assert!(s.is_some_and(|s| s.success()), "{}", rig.log("coordinator"));
    for a in &mut agents {
        assert!(wait(a, Duration::from_secs(10)).is_some_and(|s| s.success()));
    }
    // Nothing of the store is on the local disk.
    assert!(!Path::new("s3:").exists());

    let out = rig.dir.path().join("dual.npy");
    run_ok(
        Command::new(bin("coordinator"))
            .args(["relight", url, "--out"])
            .arg(&out)
            .env("AWS_ENDPOINT", &endpoint)
            .envs(ENV),
    );
    let (_, v) = read_npy_f32(&out).unwrap();
    let dual: Vec<[f32; 3]> = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
    let scene = SimScene::build(rig.cfg.scene_params()).unwrap();
    let e = rel_rmse(&dual, &scene.dual_of_ones());
    println!("dual image relit from object storage vs truth: {e:.4}");
    assert!(e < 0.05, "{e}");

    // The library reads it too, and a missing store is named.
    std::env::set_var("AWS_ENDPOINT", &endpoint);
    for (k, v) in ENV {
        std::env::set_var(k, v);
    }
    let store = Store::open(Path::new(url)).unwrap();
    assert!(store.manifest.complete);
    assert_eq!(store.read_transport().unwrap().cameras.len(), 2);
    let e = Store::open(Path::new("s3://rig/nothing-here"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("s3://rig/nothing-here/manifest.json"), "{e}");
    let _ = moto.kill();
    let _ = moto.wait();
}
