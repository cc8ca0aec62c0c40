"""Reads a dual-photography store with numpy and scipy only, following
docs/store.md, and writes the dual image under a floodlight from every camera
(box reconstruction: each stored value spread evenly over its projector block).

    python3 read_store.py STORE OUT.npy [EXPORT.npz OUT_CAM0.npy]

With an export of camera 0 (`coordinator export --format npz`), it also writes
camera 0's dual image computed from that matrix with scipy.sparse.load_npz.
"""
import json
import sys

import numpy as np
import scipy.sparse as sp


def block_rect(grid, b, W, H):
    """Projector pixel rectangle (x0, x1, y0, y1) of block b (docs/store.md)."""
    if "quad" in grid:
        n = 2 ** grid["quad"]["level"]
        bx, by = b % n, b // n
        return (bx * W) // n, ((bx + 1) * W) // n, (by * H) // n, ((by + 1) * H) // n
    s = grid["square"]["size"]
    cols = -(-W // s)
    sx, sy = b % cols, b // cols
    return sx * s, min((sx + 1) * s, W), sy * s, min((sy + 1) * s, H)


def dual_image(store):
    m = json.load(open(store + "/manifest.json"))
    assert m["format"] == "dual-photography-store" and m["version"] == 1
    W, H = m["projector"]["width"], m["projector"]["height"]
    dual = np.zeros((H, W, 3))
    for cam in m["cameras"]:
        pixels = cam["width"] * cam["height"]
        for lv in cam["levels"]:
            d = store + "/" + lv["path"]
            data = np.load(d + "/data.npy")
            indices = np.load(d + "/indices.npy")
            indptr = np.load(d + "/indptr.npy")
            for c in range(3):
                T = sp.csc_array((data[:, c], indices, indptr), shape=(pixels, lv["blocks"]))
                light = np.ones(pixels)          # c'' = 1: the camera is a white light
                per_block = T.T @ light          # T^T c''
                for b in np.nonzero(per_block)[0]:
                    x0, x1, y0, y1 = block_rect(lv["grid"], int(b), W, H)
                    area = (x1 - x0) * (y1 - y0)
                    if area:
                        dual[y0:y1, x0:x1, c] += per_block[b] / area
    return dual.astype(np.float32)


def main():
    store, out = sys.argv[1], sys.argv[2]
    np.save(out, dual_image(store))
    if len(sys.argv) > 4:
        m = json.load(open(store + "/manifest.json"))
        W, H = m["projector"]["width"], m["projector"]["height"]
        T = sp.load_npz(sys.argv[3])          # rows 3 * pixel + channel, columns v * W + u
        rows = T.shape[0]
        dual = np.zeros((H * W, 3))
        for c in range(3):
            light = np.zeros(rows)
            light[c::3] = 1.0
            dual[:, c] = T.T @ light
        np.save(sys.argv[4], dual.reshape(H, W, 3).astype(np.float32))


if __name__ == "__main__":
    main()
