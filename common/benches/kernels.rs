//! Criterion benches of the kernels behind `coordinator bench`'s figures, on the
//! same inputs (`common::benchdata`): `cargo bench -p common --bench kernels`
//! (a group alone: `cargo bench -p common --bench kernels -- codec`; inputs
//! are built only for the benches the filter selects). Each group states its
//! throughput, so criterion prints bytes per second next to the time, and the
//! memory-bound kernels have their reference beside them: `agent/memory-pass`
//! reads the bracket once, `codec/memcpy` copies the entries, `relight/read`
//! reads as many bytes as a dual image does. The targets and the latest
//! figures are in `docs/performance.md`.

use common::benchdata::{self, AgentInput};
use common::colouring::Colouring;
use common::column::{self, DecodeLimits};
use common::relight::{self, Reconstruction};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use rayon::prelude::*;
use std::hint::black_box;
use std::time::Duration;

fn planner(c: &mut Criterion) {
    let mut g = c.benchmark_group("planner");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    let mut input = None;
    g.bench_function("dsatur-1M-blocks-4x640x480", |b| {
        let input = input.get_or_insert_with(benchdata::planner_input);
        b.iter(|| {
            let mut p =
                common::acquisition::AdaptivePlanner::new(input.projector, Colouring::Dsatur);
            black_box(p.plan_children(input.parent_level, &input.summaries))
        })
    });
    g.finish();
}

fn agent(c: &mut Criterion) {
    for (w, h) in [(640u32, 480u32), (2048, 2048)] {
        let mut g = c.benchmark_group(format!("agent-{w}x{h}"));
        g.sample_size(10);
        // Throughput over the bracket's raw bytes (four exposures of 6 B a pixel).
        g.throughput(Throughput::Bytes(w as u64 * h as u64 * 24));
        let mut input: Option<(AgentInput, Vec<common::acquisition::Rgb>, usize)> = None;
        let mut made = || {
            let i = benchdata::agent_input(w, h);
            let img = i.merge();
            (i, img, 0)
        };
        // Into a buffer used before, as the agent's pipeline merges (the
        // tracker hands buffers back), and into fresh memory.
        g.bench_function("merge", |b| {
            let (i, img, _) = input.get_or_insert_with(&mut made);
            let mut out = img.clone();
            b.iter(|| i.merge_into(black_box(&mut out)))
        });
        g.bench_function("merge-fresh", |b| {
            let (i, _, _) = input.get_or_insert_with(&mut made);
            b.iter(|| black_box(i.merge()))
        });
        // Each observation is given its own copy of the image (made outside
        // the timed part): the tracker may keep it.
        for (name, every) in [("track-every-pixel", true), ("track-7-of-16", false)] {
            g.bench_function(name, |b| {
                let (i, img, f) = input.get_or_insert_with(&mut made);
                b.iter_batched(
                    || img.clone(),
                    |copy| {
                        let at = if every {
                            &mut i.every_pixel
                        } else {
                            &mut i.some_pixels
                        };
                        at.observe(*f, copy);
                        *f += 1;
                    },
                    criterion::BatchSize::LargeInput,
                )
            });
        }
        // The reference: one pass over the bracket's bytes, on all cores.
        g.bench_function("memory-pass", |b| {
            let (i, _, _) = input.get_or_insert_with(&mut made);
            b.iter(|| black_box(i.memory_pass()))
        });
        g.finish();
    }
}

fn codec(c: &mut Criterion) {
    // Built whatever the filter (a few seconds): the throughput needs its size.
    let input = benchdata::codec_input();
    let blobs: Vec<Vec<u8>> = input
        .levels
        .iter()
        .map(|l| column::encode(l, &input.opts))
        .collect();
    let limits = DecodeLimits {
        blocks: u32::MAX,
        pixels: u32::MAX,
        max_entries: input.entries(),
    };
    let mut g = c.benchmark_group("codec");
    // Throughput over the entries' 16 bytes (pixel, RGB f32), as the bench's table.
    g.throughput(Throughput::Bytes(16 * input.entries() as u64));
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
    // The 16-camera capture takes a minute or more here: built only when
    // selected, so there is no throughput line; `read` reads the same bytes,
    // so the two times compare directly.
    let mut g = c.benchmark_group("relight");
    let mut t = None;
    g.bench_function("dual-16-cameras-bicubic", |b| {
        let t = t.get_or_insert_with(|| benchdata::relight_input(16));
        b.iter(|| black_box(relight::dual_of_ones(t, Reconstruction::Bicubic)))
    });
    // The reference: a parallel read of as many bytes as the dual image reads.
    g.bench_function("read", |b| {
        let t = t.get_or_insert_with(|| benchdata::relight_input(16));
        let buf: Vec<f32> = vec![1.0; (benchdata::transport_bytes(t) / 4) as usize];
        b.iter(|| black_box(buf.par_iter().sum::<f32>()))
    });
    g.finish();
}

criterion_group!(kernels, planner, agent, codec, relight);
criterion_main!(kernels);
