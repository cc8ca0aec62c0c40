//! The Python decoder of `docs/column-encoding.md`, run as the page prints it,
//! against blobs written by `common::column::encode`: it must return exactly
//! what the Rust decoder returns, and reject what the Rust decoder rejects.

use common::acquisition::TransportEntry;
use common::column::{decode, encode, DecodeLimits, EncodeOptions, ValueFormat};
use e2e::{python_with, run_ok, TempDir};
use std::path::Path;
use std::process::Command;

/// The page's one Python code block under "A decoder in Python".
fn documented_decoder() -> String {
    let page = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/column-encoding.md"),
    )
    .expect("docs/column-encoding.md");
    let section = &page[page.find("## A decoder in Python").expect("the section")..];
    let start = section.find("```python\n").expect("a python block") + "```python\n".len();
    let end = start + section[start..].find("```").expect("the block's end");
    section[start..end].to_string()
}

fn entries(n: u32, seed: u32) -> Vec<TransportEntry> {
    let mut x = seed.wrapping_mul(2654435761) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 17;
        x ^= x << 5;
        x
    };
    (0..n)
        .map(|i| {
            let mut v = || (next() % 100_000) as f32 * 1e-3 - 5.0;
            TransportEntry {
                block: i / 97,
                pixel: (i * 7919) % 65_536,
                rgb: [v(), v(), v()],
            }
        })
        .collect()
}

#[test]
fn the_documented_python_decoder_agrees_with_decode() {
    let py = python_with(&[("numpy", "numpy"), ("zstandard", "zstandard")]);
    let dir = TempDir::new("column-python");
    let agent = EncodeOptions {
        quantum: 1e-3,
        mantissa_bits: 7,
        ..Default::default()
    };
    let f32 = EncodeOptions {
        values: ValueFormat::F32,
        ..Default::default()
    };
    // Enough entries for the encoder's two threads, a few, none.
    let big = encode(&entries(40_000, 1), &agent);
    let mut blobs: Vec<(&str, Vec<u8>, bool)> = vec![
        ("f16, 40k entries, rounded", big.clone(), true),
        (
            "f16, every bit",
            encode(&entries(3_000, 2), &EncodeOptions::default()),
            true,
        ),
        ("f32", encode(&entries(500, 3), &f32), true),
        ("empty", encode(&[], &EncodeOptions::default()), true),
    ];
    let mut trailing = big.clone();
    trailing.push(0);
    blobs.push(("a trailing byte", trailing, false));
    blobs.push(("cut short", big[..big.len() - 1].to_vec(), false));
    blobs.push(("no frame", big[..19].to_vec(), false));

    let (blocks, pixels) = (1 << 20, 1 << 20);
    let limits = DecodeLimits {
        blocks,
        pixels,
        max_entries: 1 << 24,
    };
    let mut cases = Vec::new();
    for (i, (_, blob, _)) in blobs.iter().enumerate() {
        let path = dir.path().join(format!("{i}.dptc"));
        std::fs::write(&path, blob).unwrap();
        cases.push(path.display().to_string());
    }
    let script = format!(
        "{}\n{}",
        documented_decoder(),
        r#"
import json, sys
out = []
for path in json.load(open(sys.argv[1])):
    try:
        b, p, v = decode_dptc(open(path, "rb").read(), 1 << 20, 1 << 20, 1 << 24)
        out.append({"ok": [b.tolist(), p.tolist(), v.astype(float).tolist()]})
    except ValueError as e:
        out.append({"err": str(e)})
json.dump(out, open(sys.argv[2], "w"))
"#
    );
    let script_path = dir.path().join("decode.py");
    std::fs::write(&script_path, script).unwrap();
    let cases_path = dir.path().join("cases.json");
    std::fs::write(&cases_path, serde_json::to_string(&cases).unwrap()).unwrap();
    let out_path = dir.path().join("out.json");
    run_ok(
        Command::new(&py)
            .arg(&script_path)
            .arg(&cases_path)
            .arg(&out_path),
    );
    let out: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(&out_path).unwrap()).unwrap();
    assert_eq!(out.len(), blobs.len());

    for ((name, blob, valid), got) in blobs.iter().zip(&out) {
        let rust = decode(blob, &limits);
        assert_eq!(rust.is_ok(), *valid, "{name}: Rust says {rust:?}");
        let Some(ok) = got.get("ok") else {
            assert!(
                !valid,
                "{name}: Python rejected a valid blob: {}",
                got["err"]
            );
            println!(
                "{name}: Python: {}; Rust: {}",
                got["err"],
                rust.unwrap_err()
            );
            continue;
        };
        assert!(valid, "{name}: Python accepted an invalid blob");
        let want = rust.unwrap();
        let ids = |k: usize| -> Vec<u64> {
            ok[k]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_u64().unwrap())
                .collect()
        };
        let (b, p) = (ids(0), ids(1));
        let v = ok[2].as_array().unwrap();
        assert_eq!(b.len(), want.len(), "{name}: entry count");
        for (i, e) in want.iter().enumerate() {
            assert_eq!(
                (b[i], p[i]),
                (u64::from(e.block), u64::from(e.pixel)),
                "{name}: entry {i}"
            );
            let rgb = v[i].as_array().unwrap();
            // Both decoders compute the value exactly in f64 and round it to f32.
            let got: Vec<f32> = rgb.iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(got, e.rgb, "{name}: entry {i}");
        }
        println!("{name}: {} entries, equal", want.len());
    }
}
