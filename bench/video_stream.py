"""Live video cost: H.264 encode + RTP send per 640x480 frame, and what the vehicle loop pays.

    python bench/video_stream.py [--frames 150] [--steps 3000]

1. encode + packetize + send, called directly (what the streamer's thread does per frame),
   mono and colour, frames of the leader-follow scene along a moving view; the camera's
   own JPEG encode of the same frames is timed alongside as the baseline, with the ratio
   from the same run (the 2 cores are shared: absolute times are noisy).
2. ``push()``: the only call the vehicle loop makes (a bounded-queue put), in µs.
3. ``VehicleSim.step()`` in free-running blocks with the streamer off and on (its thread
   encoding the camera's JPEGs, at most ``fps`` per wall second), alternated: the loop
   thread's CPU per step (what the loop itself does more: the pushes) and its wall time
   per step (which also shows the encoder thread competing for the shared cores).

The destination is a loopback UDP socket bound by this script and never read (the kernel
drops what overflows its buffer), so sends succeed as with a viewer listening.
"""

import argparse
import socket
import time

import _common
import cv2
import numpy as np

from vtrack import config as scenario
from vtrack.geometry.so3 import rot_z
from vtrack.vehicle.camera.render import Scene
from vtrack.vehicle.camera.sensor import CameraSensor
from vtrack.vehicle.camera.stream import VideoStreamer, wait_idle
from vtrack.vehicle.physics.gimbal import GimbalState
from vtrack.vehicle.vehicle_sim import VehicleSim
from vtrack.vehicle.world.leader import Leader


def views(sc, color, n):
    base = Scene.from_scenario(sc)
    scene = base if not color else Scene(
        channels=3, ground_texel=sc.ground.texture_m_per_px, seed=sc.seed, markers=base.markers,
        aruco_dictionary=sc.ground.aruco_dictionary, pattern=base.pattern)
    cam = CameraSensor.from_scenario(sc, scene)
    leader = Leader.from_scenario(sc)
    out = []
    for k in range(n):  # a smooth flight: 30 fps of a camera moving ~0.1 m and turning
        ls = leader.state(k / 30)
        x = ls.x_IL_I + np.array([0.1 * k % 12 - 6, 1.0, 0.0])
        x[2] = -8.0
        out.append(cam.image(x, rot_z(0.01 * k), GimbalState(), ls).copy())
    return cam, out


def p90(xs):
    return _common.percentile(xs, 90) * 1e3


def encode_cost(sc, color, n, port, warmup=5):
    """H.264 encode+send and the JPEG baseline timed frame by frame, interleaved, so the
    machine's load hits both alike; the ratio is the median of per-frame ratios."""
    cam, imgs = views(sc, color, n)
    st = VideoStreamer(640, 480, fps=30, dest=("127.0.0.1", port))
    st._open_socket()  # no thread: the encoder and the socket, called directly
    st._open_encoder()
    q = cam.quality
    enc, jpg, enc_cpu, jpg_cpu = [], [], [], []
    for k in range(n + warmup):
        img = imgs[k % n]
        t0, c0 = time.perf_counter(), time.thread_time()
        st.encode_send(img, k / 30)
        t1, c1 = time.perf_counter(), time.thread_time()
        cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
        t2, c2 = time.perf_counter(), time.thread_time()
        if k >= warmup:
            enc.append(t1 - t0)
            jpg.append(t2 - t1)
            enc_cpu.append(c1 - c0)
            jpg_cpu.append(c2 - c1)
    name = "colour" if color else "mono"
    # CPU time of this thread (x264 with threads=1 and libjpeg both run in it): what the
    # work costs, without the time spent waiting for a core on a loaded machine
    mc = _common.report(f"{name} H.264 encode+RTP send, CPU", enc_cpu)
    print(f"{'':<44} p90 {p90(enc_cpu):7.3f} ms")
    mjc = _common.report(f"{name} JPEG q{q} encode (baseline), CPU", jpg_cpu)
    print(f"{'':<44} p90 {p90(jpg_cpu):7.3f} ms   ratio H.264 / JPEG = {mc / mjc:.2f}")
    _common.report(f"{name} H.264 encode+RTP send, wall", enc)
    print(f"{'':<44} p90 {p90(enc):7.3f} ms   "
          f"{st.bytes_sent * 8 / max(1, st.encoded) / 1000:.0f} kbit/frame "
          f"({st.bytes_sent * 8 * 30 / max(1, st.encoded) / 1e6:.2f} Mbit/s at 30 fps), "
          f"{st.packets_sent / max(1, st.encoded):.1f} RTP packets/frame")
    _common.report(f"{name} JPEG q{q} encode (baseline), wall", jpg)
    ratio = float(np.median(np.array(enc) / np.array(jpg)))
    print(f"{'':<44} p90 {p90(jpg):7.3f} ms   ratio H.264 / JPEG = {ratio:.2f} "
          f"(median of per-frame ratios)")
    st._sock.close()
    return mc, mjc


def push_cost(sc, port, n):
    _, imgs = views(sc, False, 8)
    st = VideoStreamer(640, 480, fps=30, dest=("127.0.0.1", port), queue_size=2,
                       max_wall_fps=None).start()  # every push reaches the queue
    out = []
    for k in range(n):
        t = time.perf_counter()
        st.push(imgs[k % 8], k / 30)
        out.append(time.perf_counter() - t)
        time.sleep(0.001)
    wait_idle(st)
    st.stop()
    _common.report("push() in the caller", out, 1e6, "µs")
    print(f"{'':<44} p90 {_common.percentile(out, 90) * 1e6:7.1f} µs   counters {st.stats()}")


def loop_cost(sc, port, steps, blocks=4):
    sims = {False: VehicleSim(sc, 1, "air"), True: VehicleSim(sc, 1, "air")}
    st = VideoStreamer(640, 480, fps=sc.camera.rate_hz, dest=("127.0.0.1", port)).start()
    per = {False: [], True: []}
    cpu = {False: [], True: []}
    for b in range(2 * blocks):
        on = bool(b % 2)
        sim = sims[on]
        t0, c0 = time.perf_counter(), time.thread_time()
        for _ in range(steps):
            _, frames = sim.step()
            if on:
                for fr in frames:
                    st.push_jpeg(fr.jpeg, fr.meta.t_exposure_s)
        per[on].append((time.perf_counter() - t0) / steps)
        cpu[on].append((time.thread_time() - c0) / steps)
    wait_idle(st)
    st.stop()
    off, on = np.median(per[False]) * 1e6, np.median(per[True]) * 1e6
    coff, con = np.median(cpu[False]) * 1e6, np.median(cpu[True]) * 1e6
    print(f"VehicleSim.step() free-running, camera {sc.camera.rate_hz:g} Hz "
          f"({blocks} alternating blocks of {steps} steps each):")
    print(f"{'':<4}loop thread CPU: streamer off {coff:.0f} µs/step, on {con:.0f} µs/step, "
          f"ratio on/off = {con / coff:.2f}")
    print(f"{'':<4}wall:            streamer off {off:.0f} µs/step, on {on:.0f} µs/step, "
          f"ratio on/off = {on / off:.2f} (the encoder thread competes for the same cores)")
    s = st.stats()
    print(f"{'':<4}streamer counters: in {s['frames_in']}, encoded {s['encoded']}, "
          f"dropped {s['dropped']}, rate-limited {s['rate_limited']} (free-running sim "
          f"time outpaces real time; at most {sc.camera.rate_hz:g} frames per wall second)")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--steps", type=int, default=3000)
    args = ap.parse_args()
    import av
    print(f"command: python bench/video_stream.py --frames {args.frames} --steps {args.steps}")
    print(f"PyAV {av.__version__}, FFmpeg libavcodec {av.library_versions['libavcodec']}, "
          f"libx264 preset=ultrafast tune=zerolatency profile=baseline threads=1; "
          f"OpenCV {cv2.__version__}")
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    sc = scenario.load("leader-follow")
    m, mj = encode_cost(sc, False, args.frames, port)
    encode_cost(sc, True, args.frames, port)
    push_cost(sc, port, args.frames)
    loop_cost(sc, port, args.steps)
    print(f"at {sc.camera.rate_hz:g} fps the mono stream takes ~{m * sc.camera.rate_hz / 10:.0f}% "
          f"of a core in this run (median x rate; the camera's own JPEG encode "
          f"~{mj * sc.camera.rate_hz / 10:.0f}%)")
    sink.close()


if __name__ == "__main__":
    main()
