"""Benchmark the body model: forward, full Jacobian, joints-only FK, and the tracker's hot call
(``BodyModel.pose_vertices`` of the M = 600 tracking vertices, as ``local_opt.pose_body`` makes it).

    python scripts/bench_body.py [--device cpu|cuda] [--threads N]

Prints a table and writes bench/body.json.
"""

from __future__ import annotations

import argparse

import torch

from torchtrack.bench_report import print_table, time_ms, write_json
from torchtrack.body import BodyModel
from torchtrack.track.local_opt import body_template, tracking_vertex_ids


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--out", default=None, help="JSON path (default bench/body.json)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dev = args.device
    model = BodyModel.load(num_components=13).to(dev)
    gen = torch.Generator().manual_seed(0)

    def inputs(B):
        return (torch.randn(B, 13, generator=gen).to(dev), (torch.rand(B, 31, generator=gen) * 0.6 - 0.3).to(dev))

    rows = []
    with torch.no_grad():
        s1, p1 = inputs(1)
        rows.append({"case": "forward (vertices+normals)", "batch": 1, "ms": time_ms(lambda: model(s1, p1), device=dev)})
        s2, p2 = inputs(1024)
        rows.append({"case": "forward (vertices+normals)", "batch": 1024,
                     "ms": time_ms(lambda: model(s2, p2), repeats=3, warmup=1, device=dev)})
        rows.append({"case": "full Jacobian (vertices+joints, shape+pose)", "batch": 1,
                     "ms": time_ms(lambda: model.jacobian(s1, p1), device=dev)})
        rows.append({"case": "forward + full Jacobian (forward_with_jacobian)", "batch": 1,
                     "ms": time_ms(lambda: model.forward_with_jacobian(s1, p1), device=dev)})
        s3, p3 = inputs(50_000)
        rows.append({"case": "joints-only FK", "batch": 50_000,
                     "ms": time_ms(lambda: model.joints(s3, p3), repeats=3, warmup=1, device=dev)})
        ids = tracking_vertex_ids(model).to(dev)
        tpl = body_template(model, model.actor_vertices("M1"), ids)
        for B in (1, 8):
            q = inputs(B)[1]
            for jac in (True, False):
                call = lambda q=q, jac=jac: model.pose_vertices(  # noqa: E731
                    tpl.rest_points, q, tpl.ids, jacobian=jac, rest_joints=tpl.rest_joints, rest_normals=tpl.rest_normals)
                rows.append({"case": f"pose_vertices M=600{' + Jacobian' if jac else ''}", "batch": B,
                             "ms": time_ms(call, repeats=200, warmup=10, device=dev)})
    print_table(rows, ["case", "batch", "ms"])
    results = {
        "forward_b1_ms": rows[0]["ms"], "forward_b1024_ms": rows[1]["ms"], "jacobian_b1_ms": rows[2]["ms"],
        "forward_plus_jacobian_b1_ms": rows[3]["ms"], "joints_fk_b50000_ms": rows[4]["ms"],
        "pose_vertices_jac_b1_ms": rows[5]["ms"], "pose_vertices_b1_ms": rows[6]["ms"],
        "pose_vertices_jac_b8_ms": rows[7]["ms"], "pose_vertices_b8_ms": rows[8]["ms"],
        "targets": {"forward_plus_jacobian_b1_ms": 3.0, "joints_fk_b50000_ms": 1000.0,
                    "pose_vertices_jac_b1_ms": 1.0, "pose_vertices_b1_ms": 0.5}, "device": dev,
    }
    print(f"wrote {write_json('body', results, args.out)}")


if __name__ == "__main__":
    main()
