#!/usr/bin/env python3
"""How large the recorded egocentric cloud would be in other encodings, and how fast it compresses.

    python3 tools/cloud_size_study.py DEMO.mcap

Reads every `/camera/ego/points` message of a demonstration (float32 x, y, z, r, g, b per point),
re-encodes it as float16, and as int16 in 0.25 mm units (the depth unit) with u8 colour, and
compresses each frame with zstd at levels 1-3, as the recorder does. Prints the sizes, the
compression time per frame and the largest coordinate error of each encoding. Needs
`pip install mcap mcap-protobuf-support zstandard numpy`.
"""
import sys
import time

import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

DEPTH_UNIT_M = 0.00025


def main(path):
    clouds = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, _, pc in reader.iter_decoded_messages(topics=["/camera/ego/points"]):
            clouds.append(np.frombuffer(bytes(pc.data), dtype="<f4").reshape(-1, pc.point_stride // 4))
    if not clouds:
        sys.exit(f"{path}: no /camera/ego/points messages")
    points = np.concatenate(clouds)
    xyz = points[:, :3]
    print(f"{len(clouds)} frames, {points.shape[1]} float32 fields per point")
    print("colours are whole numbers:", bool(np.all(points[:, 3:] == np.round(points[:, 3:]))))
    quantised = np.round(xyz / DEPTH_UNIT_M) * DEPTH_UNIT_M
    print(f"int16 in 0.25 mm: max error {np.abs(quantised - xyz).max() * 1e3:.3f} mm")
    half = xyz.astype(np.float16).astype(np.float32)
    print(f"float16: max error {np.abs(half - xyz).max() * 1e3:.3f} mm")

    encodings = {
        "float32 (recorded)": lambda a: a.tobytes(),
        "float16": lambda a: a.astype("<f2").tobytes(),
        "int16 0.25 mm + u8 colour": lambda a: np.round(a[:, :3] / DEPTH_UNIT_M).astype("<i2").tobytes()
        + a[:, 3:].astype("u1").tobytes(),
    }
    for name, encode in encodings.items():
        raw = [encode(c) for c in clouds]
        for level in (1, 2, 3):
            compressor = zstandard.ZstdCompressor(level=level)
            start = time.perf_counter()
            size = sum(len(compressor.compress(r)) for r in raw)
            ms = (time.perf_counter() - start) * 1e3 / len(raw)
            print(
                f"{name:28s} zstd {level}: {sum(map(len, raw)) / 1e6:7.1f} MB raw -> "
                f"{size / 1e6:6.1f} MB, {ms:.2f} ms/frame"
            )


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
