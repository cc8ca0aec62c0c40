//! Criterion benches of the kernels behind `coordinator bench`'s figures, on the
//! same inputs (`common::benchdata`): `cargo bench -p common --bench kernels`
//! (a group alone: `cargo bench -p common --bench kernels -- codec`). Each
//! group states its throughput, so criterion prints bytes per second next to
//! the time, and the memory-bound kernels have their reference beside them:
//! `agent/memory-pass-*` reads the bracket once, `relight/read` reads as many
//! bytes as a dual image does. The targets and the latest figures are in
//! `docs/performance.md`.

use common::benchdata;
use common::colouring::Colouring;
use common::column::{self, DecodeLimits};
use common::relight::{self, Reconstruction};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rayon::prelude::*;
use std::hint::black_box;
use std::time::Duration;

fn planner(c: &mut Criterion) {
    let input = benchdata::planner_input();
    let mut g = c.benchmark_group("planner");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    g.throughput(Throughput::Elements(input.candidate_blocks() as u64));
    g.bench_function("dsatur-1M-blocks-4x640x480", |b| {
        b.iter(|| {
            let mut p =
                common::acquisition::AdaptivePlanner::new(input.projector, Colouring::Dsatur);
            black_box(p.plan_children(input.parent_level, &input.summaries))
        })
    });
    g.finish();
}

fn agent(c: &mut Criterion) {
    let mut g = c.benchmark_group("agent");
    g.sample_size(10);
    for (w, h) in [(640u32, 480u32), (2048, 2048)] {
        let mut input = benchdata::agent_input(w, h);
        let size = format!("{w}x{h}");
        g.throughput(Throughput::Bytes(input.bracket_bytes() as u64));
        g.bench_function(BenchmarkId::new("merge", &size), |b| {
            b.iter(|| black_box(input.merge()))
        });
        let img = input.merge();
        let frames = input.plan.frames.len();
        let mut f = 0;
        g.bench_function(BenchmarkId::new("track", &size), |b| {
            b.iter(|| {
                input.tracker.observe(f % frames, &img);
                f += 1;
            })
        });
        // The reference: one pass over the bracket's bytes, on all cores.
        g.bench_function(BenchmarkId::new("memory-pass", &size), |b| {
            b.iter(|| {
                input
                    .raw
                    .iter()
                    .map(|f| {
                        f.data
                            .par_iter()
                            .map(|v| v[0] as u64 + v[1] as u64 + v[2] as u64)
                            .sum::<u64>()
                    })
                    .sum::<u64>()
            })
        });
    }
    g.finish();
}

fn codec(c: &mut Criterion) {
    let input = benchdata::codec_input();
    let entries = input.entries();
    let blobs: Vec<Vec<u8>> = input
        .levels
        .iter()
        .map(|l| column::encode(l, &input.opts))
        .collect();
    let limits = DecodeLimits {
        blocks: u32::MAX,
        pixels: u32::MAX,
        max_entries: entries,
    };
    let mut g = c.benchmark_group("codec");
    // Throughput over the entries' 16 bytes (pixel, RGB f32), as the bench's table.
    g.throughput(Throughput::Bytes(entries as u64 * 16));
    g.bench_function("encode", |b| {
        b.iter(|| {
            for l in &input.levels {
                black_box(column::encode(l, &input.opts));
            }
        })
    });
    g.bench_function("decode", |b| {
        b.iter(|| {
            for blob in &blobs {
                black_box(column::decode(blob, &limits).expect("our own blob decodes"));
            }
        })
    });
    g.bench_function("memcpy", |b| b.iter(|| black_box(input.levels.to_vec())));
    g.finish();
}

fn relight(c: &mut Criterion) {
    let t = benchdata::relight_input(16);
    let bytes = benchdata::transport_bytes(&t);
    let buf: Vec<f32> = vec![1.0; (bytes / 4) as usize];
    let mut g = c.benchmark_group("relight");
    g.throughput(Throughput::Bytes(bytes));
    g.bench_function("dual-16-cameras-bicubic", |b| {
        b.iter(|| black_box(relight::dual_of_ones(&t, Reconstruction::Bicubic)))
    });
    // The reference: a parallel read of as many bytes.
    g.bench_function("read", |b| {
        b.iter(|| black_box(buf.par_iter().sum::<f32>()))
    });
    g.finish();
}

criterion_group!(kernels, planner, agent, codec, relight);
criterion_main!(kernels);
