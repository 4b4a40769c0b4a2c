"""Benchmark the depth renderer (and the sensor stages around it).

    python scripts/bench_render.py [--device cpu|cuda] [--threads N] [--repeats 30]
                                   [--batch 1024] [--mesh auto|body|mannequin]

Cases: one Kinect v1 frame at 320x240 and 640x480 of the body 2.6 m from the
camera (a new random pose every repetition; median after warm-up), with and
without back-face culling; a batch of random poses at 64x48 (chunked); the
Kinect v1 noise model and foreground segmentation at 640x480 with floor and
wall. Peak memory of the batch on CPU: the growth of the resident set during
one batch render in a fresh process (sampled every millisecond from
/proc/self/statm), output included; on CUDA, torch.cuda.max_memory_allocated. Uses the body
model when models/body_model.npz loads, else the stand-in mannequin with the
same face count (the JSON says which). Prints a table and writes bench/render.json.
"""

from __future__ import annotations

import argparse
import math
import os
import threading
import time

import torch

from torchtrack.bench_report import print_table, write_json
from torchtrack.sensor.camera import BENCHMARK_EYE, BENCHMARK_TARGET, camera_preset, look_at
from torchtrack.sensor.mannequin import mannequin_mesh
from torchtrack.sensor.noise import KinectV1Noise
from torchtrack.sensor.render import render_depth
from torchtrack.sensor.scene import default_room, render_scene
from torchtrack.sensor.segment import segment_foreground


def load_meshes(kind: str, batch: int, device: str):
    """(name, vertices (B, P, 3), faces (F, 3)): random poses of the body model, or the
    mannequin jittered by small random translations."""
    if kind in ("auto", "body"):
        try:
            from torchtrack.body import BodyModel, skeleton

            model = BodyModel.load(num_components=13)
            lo, hi = (torch.nan_to_num(t, posinf=0.0, neginf=0.0) for t in skeleton.dof_limits())
            g = torch.Generator().manual_seed(0)
            pose = torch.zeros(batch, 31)
            pose[:, 4:] = 0.6 * (lo[4:] + (hi[4:] - lo[4:]) * torch.rand(batch, 27, generator=g))
            pose[:, 3] = (torch.rand(batch, generator=g) * 2 - 1) * math.pi
            with torch.no_grad():
                V = torch.cat([model(0.8 * torch.randn(len(p), 13, generator=g), p).vertices
                               for p in pose.split(256)])
            return "body_model", V.to(device), model.faces.to(device)
        except Exception as exc:  # noqa: BLE001
            if kind == "body":
                raise
            print(f"body model unavailable ({exc}); using the mannequin")
    V, F = mannequin_mesh()
    g = torch.Generator().manual_seed(0)
    Vb = V[None] + 0.05 * torch.randn(batch, 1, 3, generator=g) * torch.tensor([1.0, 1.0, 0.0])
    return "mannequin", Vb.to(device), F.to(device)


class PeakRSS:
    """Samples the resident set size (/proc/self/statm) every millisecond in a thread;
    ``growth_mb`` is the peak minus the size at entry (Linux only, else NaN)."""

    def __enter__(self):
        self._page = os.sysconf("SC_PAGE_SIZE")
        self.start = self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _rss(self) -> float:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * self._page / 2 ** 20
        except OSError:
            return math.nan

    def _run(self):
        while not self._stop.wait(0.001):
            self.peak = max(self.peak, self._rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.peak = max(self.peak, self._rss())
        self.growth_mb = self.peak - self.start


def batch_memory_mb(mesh_kind: str, batch: int, threads: int | None) -> float:
    """Resident-set growth (MB) of one batch render at 64x48, in a fresh process whose
    allocator returns freed memory to the system (so earlier work cannot hide it)."""
    from torchtrack.runtime import keep_freed_memory

    keep_freed_memory(threshold_bytes=128 * 1024)            # back to glibc-like defaults
    if threads:
        torch.set_num_threads(threads)
    _, V, F = load_meshes(mesh_kind, batch, "cpu")
    small = camera_preset("kinect_v1", look_at(BENCHMARK_EYE, BENCHMARK_TARGET)).resized(64, 48)
    with PeakRSS() as rss:
        render_depth(V, F, small)
    return rss.growth_mb


def timed(fn, repeats: int, warmup: int, sync, cpu: list | None = None) -> list[float]:
    """Sorted wall times (ms) of fn(i); process CPU times (ms) go to ``cpu`` if given."""
    for i in range(warmup):
        fn(i)
    sync()
    out = []
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(i)
        sync()
        out.append((time.perf_counter() - t0) * 1e3)
        if cpu is not None:
            cpu.append((time.process_time() - c0) * 1e3)
    return sorted(out)


def stats(times: list[float], cpu: list[float]) -> dict:
    """Wall-time median, p90, min; median process CPU time (all threads) - on a shared,
    busy machine the CPU time shows the work, the wall time includes waiting for a core."""
    cpu = sorted(cpu)
    return {"render_ms": times[len(times) // 2], "render_ms_p90": times[int(0.9 * (len(times) - 1))],
            "render_ms_min": times[0], "render_cpu_ms": cpu[len(cpu) // 2]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--mesh", choices=["auto", "body", "mannequin"], default="auto")
    ap.add_argument("--out", default=None, help="JSON path (default bench/render.json)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = args.device
    cuda = dev.startswith("cuda")
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    mesh, V, F = load_meshes(args.mesh, max(args.batch, args.repeats + 3), dev)
    T = look_at(BENCHMARK_EYE, BENCHMARK_TARGET)
    rows = []
    for preset in ("kinect_v1_320", "kinect_v1"):
        cam = camera_preset(preset, T)
        for cull in (False, True):
            cpu: list[float] = []
            times = timed(lambda i: render_depth(V[i % len(V)], F, cam, cull_backfaces=cull),  # noqa: B023
                          args.repeats, 3, sync, cpu)
            rows.append({"case": "single frame", "resolution": f"{cam.width}x{cam.height}", "batch": 1,
                         "cull_backfaces": cull, **stats(times, cpu)})
    small = camera_preset("kinect_v1", T).resized(64, 48)
    Vb = V[: args.batch]
    render_depth(Vb[:64], F, small)                                  # warm-up
    if cuda:
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    t0, c0 = time.perf_counter(), time.process_time()
    out = render_depth(Vb, F, small)
    sync()
    total = (time.perf_counter() - t0) * 1e3
    total_cpu = (time.process_time() - c0) * 1e3
    if cuda:
        peak = (torch.cuda.max_memory_allocated() - base) / 2 ** 20
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(1) as pool:
            peak = pool.apply(batch_memory_mb, (args.mesh, args.batch, args.threads))
    rows.append({"case": "batch (chunked)", "resolution": "64x48", "batch": len(Vb), "cull_backfaces": False,
                 "render_ms": total, "render_cpu_ms": total_cpu, "render_ms_per_frame": total / len(Vb),
                 "frames_per_s": 1e3 * len(Vb) / total, "peak_mem_mb": peak,
                 "mean_covered_px": float((out.depth > 0).float().sum((1, 2)).mean())})
    cam = camera_preset("kinect_v1", T)
    scene = render_scene(V[0], F, cam, default_room())
    noise = KinectV1Noise()
    noise_t = timed(lambda i: noise.apply(scene.depth, cam, seed=i), max(5, args.repeats // 3), 1, sync)
    noisy = noise.apply(scene.depth, cam, seed=0).cpu()
    seg_t = timed(lambda i: segment_foreground(noisy, cam, seed=i), max(5, args.repeats // 3), 1, sync)
    rows.append({"case": "Kinect v1 noise", "resolution": "640x480", "batch": 1, "noise_ms": noise_t[len(noise_t) // 2]})
    rows.append({"case": "segmentation (floor+wall)", "resolution": "640x480", "batch": 1,
                 "segment_ms": seg_t[len(seg_t) // 2]})
    print(f"mesh: {mesh}, {V.shape[1]} vertices, {F.shape[0]} faces, device {dev}, "
          f"torch threads {torch.get_num_threads()}")
    print_table(rows, ["case", "resolution", "batch", "cull_backfaces", "render_ms", "render_ms_p90",
                       "render_cpu_ms", "render_ms_per_frame", "peak_mem_mb", "noise_ms", "segment_ms"])
    results = {"mesh": mesh, "num_vertices": int(V.shape[1]), "num_faces": int(F.shape[0]), "device": dev,
               "camera_eye": list(BENCHMARK_EYE), "cases": rows,
               "targets": {"render_ms_640x480": 20.0}}
    print(f"wrote {write_json('render', results, args.out)}")


if __name__ == "__main__":
    main()
