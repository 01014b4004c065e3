#!/usr/bin/env python3
"""Checks the robot-facing test vectors from Python, with nothing but `msgpack`.

Run from anywhere: `python3 docs/protocol/check_vectors.py`. It decodes every vector, checks
the fields against the values `docs/protocol.md` lists, re-encodes each decoded message and
compares the bytes, and encodes an observation from a plain dict, as a Python robot would.
Exits non-zero on the first mismatch.
"""
import pathlib
import struct
import sys

import msgpack

HERE = pathlib.Path(__file__).resolve().parent


def load(name):
    return bytes.fromhex((HERE / f"{name}.hex").read_text().strip())


def pack(msg):
    # Every float in the protocol is a float 32.
    return msgpack.packb(msg, use_bin_type=True, use_single_float=True)


def unpack(data):
    return msgpack.unpackb(data, raw=False)


def f32(*values):
    return b"".join(struct.pack("<f", v) for v in values)


def u16(*values):
    return b"".join(struct.pack("<H", v) for v in values)


def robot_observation(step, depth, wrist=None):
    """An observation exactly as a Python robot would build it (field order matters)."""
    return {
        "v": 1,
        "robot": "arm-1",
        "step": step,
        "stamp_ns": 1_700_000_000_123_456_789,
        "instruction": "put carrot on plate",
        "camera": {
            "width": 2,
            "height": 2,
            "rgb": bytes([255, 0, 0, 0, 255, 0, 0, 0, 255, 128, 128, 128]),
            "depth": depth,
            "intrinsics": {"fx": 2.0, "fy": 2.0, "cx": 1.0, "cy": 1.0},
            "extrinsics": [1.0, 0.0, 0.0, 0.25, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0],
        },
        "wrist_camera": wrist,
        "state": {"ee_position": [0.25, -0.125, 0.5], "ee_orientation": [0.0, 0.0, 0.0, 1.0], "gripper": 1.0},
    }


def expect(cond, what):
    if not cond:
        print(f"FAIL: {what}")
        sys.exit(1)


def main():
    checked = 0
    for name in ["observation_f32", "observation_u16", "action", "decision", "rejection"]:
        data = load(name)
        msg = unpack(data)
        expect(msg["v"] == 1, f"{name}: version")
        expect(pack(msg) == data, f"{name}: re-encoding gives the same bytes")
        checked += 1

    obs = unpack(load("observation_f32"))
    depth = obs["camera"]["depth"]
    expect(depth["encoding"] == "f32" and depth["scale"] == 1.0, "f32 depth header")
    expect(struct.unpack("<4f", depth["data"]) == (0.5, 0.75, 0.0, 1.25), "f32 depth values")
    expect(obs["wrist_camera"] is None, "no wrist camera")
    built = robot_observation(7, {"encoding": "f32", "scale": 1.0, "data": f32(0.5, 0.75, 0.0, 1.25)})
    expect(pack(built) == load("observation_f32"), "a Python-built observation equals the vector")

    wrist = {
        "width": 1,
        "height": 1,
        "rgb": bytes([10, 20, 30]),
        "depth": {"encoding": "u16", "scale": 0.001, "data": u16(120)},
        "intrinsics": {"fx": 2.0, "fy": 2.0, "cx": 1.0, "cy": 1.0},
        "extrinsics": [1.0, 0.0, 0.0, 0.25, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0],
    }
    built = robot_observation(8, {"encoding": "u16", "scale": 0.001, "data": u16(500, 750, 0, 1250)}, wrist)
    expect(pack(built) == load("observation_u16"), "a Python-built u16 observation equals the vector")

    act = unpack(load("action"))
    expect(act["step"] == 7 and act["verified"] is True, "action header")
    expect(len(act["action"]) == 7 and abs(act["action"][5] - 0.125) < 1e-7, "action values")
    expect(act["flags"] == {"fallback": False, "degraded": False, "superseded": False, "skipped_verification": False}, "action flags")

    rec = unpack(load("decision"))
    expect(rec["chosen"] == 0 and rec["scores"] == [1.5, None], "decision scores")
    expect(rec["scored_by"] == ["verifier-0", None] and rec["flags"]["degraded"] is True, "decision replicas and flags")
    expect(rec["timings"]["sample_ms"] == 20.5 and rec["timings"]["total_ms"] == 31.0, "decision timings")

    rej = unpack(load("rejection"))
    expect((rej["reason"], rej["field"], rej["step"]) == ("empty", "instruction", 9), "rejection")

    print(f"{checked} vectors checked: OK")


if __name__ == "__main__":
    main()
