"""idp3's RealSense L515 helper: streams depth (+ colour aligned to depth) to stdout.

Needs `pip install pyrealsense2==2.54.2.5684` (librealsense 2.54.2, the last release that
supports the L515). Written by idp3 next to a temp file and run as
`python3 helper.py --list` (prints a JSON device list) or
`python3 helper.py --serial S --width 640 --height 480 --fps 30` (streams frames).

Frame record, little-endian: b"RSF1", u32 header length, JSON header
{width, height, fx, fy, cx, cy, depth_scale, has_color}, width*height u16 depth units,
width*height*3 RGB bytes. The format is idp3's (src/hardware/realsense.rs).
"""

import argparse
import json
import struct
import sys


def fail(message):
    print(json.dumps({"ok": False, "error": message}))
    sys.exit(0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--list", action="store_true")
    ap.add_argument("--serial", default="")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=int, default=30)
    a = ap.parse_args()
    try:
        import pyrealsense2 as rs
    except Exception as e:  # noqa: BLE001 - any import failure means "not installed"
        fail(
            "pyrealsense2 is not importable (%s); "
            "pip install pyrealsense2==2.54.2.5684 (the last librealsense with L515 support)" % e
        )
    if a.list:
        devices = []
        for d in rs.context().query_devices():
            info = lambda k: d.get_info(k) if d.supports(k) else ""  # noqa: E731
            devices.append(
                {
                    "name": info(rs.camera_info.name),
                    "serial": info(rs.camera_info.serial_number),
                    "product_line": info(rs.camera_info.product_line),
                    "firmware": info(rs.camera_info.firmware_version),
                }
            )
        print(json.dumps({"ok": True, "devices": devices}))
        return
    cfg = rs.config()
    if a.serial:
        cfg.enable_device(a.serial)
    cfg.enable_stream(rs.stream.depth, a.width, a.height, rs.format.z16, a.fps)
    cfg.enable_stream(rs.stream.color, 960, 540, rs.format.rgb8, a.fps)
    pipe = rs.pipeline()
    profile = pipe.start(cfg)
    sensor = profile.get_device().first_depth_sensor()
    if sensor.supports(rs.option.min_distance):
        sensor.set_option(rs.option.min_distance, 0.05)
    scale = sensor.get_depth_scale()
    intr = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
    align = rs.align(rs.stream.depth)
    out = sys.stdout.buffer
    header = json.dumps(
        {
            "width": intr.width,
            "height": intr.height,
            "fx": intr.fx,
            "fy": intr.fy,
            "cx": intr.ppx,
            "cy": intr.ppy,
            "depth_scale": scale,
            "has_color": True,
        }
    ).encode()
    try:
        while True:
            frames = align.process(pipe.wait_for_frames(5000))
            depth = frames.get_depth_frame()
            color = frames.get_color_frame()
            if not depth or not color:
                continue
            out.write(b"RSF1" + struct.pack("<I", len(header)) + header)
            out.write(bytes(depth.get_data()))
            out.write(bytes(color.get_data()))
            out.flush()
    except (BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        pipe.stop()


if __name__ == "__main__":
    main()
