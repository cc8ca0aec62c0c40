//! Column blobs (`common::column`), what the coordinator decodes from every
//! agent: the first bytes of the input are the decode limits (small, so a run
//! is fast; see `dualphoto_fuzz::column_limits`), the rest is the blob.
//! Decoding never panics; what it returns respects the limits, is sorted by
//! (block, pixel) without duplicates and finite; encoding it again and decoding
//! gives the same entries (exactly for f32 blobs, to f16 precision for f16).
#![no_main]

use common::column::{self, EncodeOptions, ValueFormat};
use dualphoto_fuzz::{column_limits, COLUMN_LIMITS_LEN};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < COLUMN_LIMITS_LEN {
        return;
    }
    let (prefix, blob) = data.split_at(COLUMN_LIMITS_LEN);
    let limits = column_limits(prefix.try_into().unwrap());
    let Ok(entries) = column::decode(blob, &limits) else {
        return;
    };
    assert!(entries.len() <= limits.max_entries, "over max_entries");
    for (i, e) in entries.iter().enumerate() {
        assert!(
            e.block < limits.blocks,
            "block {} of {}",
            e.block,
            limits.blocks
        );
        assert!(
            e.pixel < limits.pixels,
            "pixel {} of {}",
            e.pixel,
            limits.pixels
        );
        assert!(
            e.rgb.iter().all(|v| v.is_finite()),
            "non-finite {:?}",
            e.rgb
        );
        if i > 0 {
            let p = &entries[i - 1];
            assert!((p.block, p.pixel) < (e.block, e.pixel), "not sorted at {i}");
        }
    }
    // Byte 5 of the blob is its value format (the decode checked it).
    let values = if blob[5] == 1 {
        ValueFormat::F32
    } else {
        ValueFormat::F16
    };
    let again = column::encode(
        &entries,
        &EncodeOptions {
            values,
            zstd_level: 1,
            quantum: 0.0,
            mantissa_bits: 10,
        },
    );
    let back = column::decode(&again, &limits).expect("a re-encoded blob decodes");
    assert_eq!(back.len(), entries.len());
    // f16: the largest magnitude keeps 11 significant bits, smaller ones at
    // least as many down to 2^-24 of the scaled largest (f16 subnormals).
    let max = entries
        .iter()
        .flat_map(|e| e.rgb)
        .fold(0f64, |m, v| m.max(f64::from(v).abs()));
    for (a, b) in entries.iter().zip(&back) {
        assert_eq!((a.block, a.pixel), (b.block, b.pixel));
        for c in 0..3 {
            let (x, y) = (f64::from(a.rgb[c]), f64::from(b.rgb[c]));
            match values {
                ValueFormat::F32 => assert_eq!(a.rgb[c].to_bits(), b.rgb[c].to_bits()),
                ValueFormat::F16 => {
                    let tol = x.abs() * 2f64.powi(-10) + max * 2f64.powi(-38) + 1e-44;
                    assert!((x - y).abs() <= tol, "{x} came back as {y} (max {max})");
                }
            }
        }
    }
});
