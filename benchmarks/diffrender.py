"""Benchmark: the differentiable renderer's forward + backward for a batch of crops (S2P3's inner loop).

One batch of B crops (default 8) at RES x RES (default 64) of an 80 x 60 x 40 mm ellipsoid (5120 faces),
poses scattered around 500 mm in front of a 612 x 512 IMX250 camera, each crop's K_crop from its
ROI (``training.crops.crop_intrinsics``). Timed: ``DiffRenderer.render`` (silhouette + normal map),
a mask L1 loss + L_physics (``training.selfsup.physics_dop``), and ``backward`` into the pose
tensors. The renderer and the student run in turn for REPEATS rounds after a warm-up round (so a
slow spell of a shared machine slows both); the ratio is the median of the rounds' ratios. The first
call compiles kernels; its time is printed separately.

Target: renderer forward + backward <= 2x the student's (preset student-cpu at the same ROI, its
pose loss + backward) forward + backward on the same batch; ``--reference resnet18`` adds the ratio
to a ResNet-18 stand-in.

    python benchmarks/diffrender.py [--batch 8] [--res 64] [--spp 4] [--repeats 21] [--threads 2]
                                    [--subdiv 4] [--reference resnet18]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch
import trimesh

from training.crops import crop_intrinsics
from training.diffrender import DiffRenderer
from training.selfsup import physics_dop

K_FULL = np.array([[1100.0, 0.0, 305.5], [0.0, 1100.0, 255.5], [0.0, 0.0, 1.0]])  # 612 x 512


def student_step(batch: int, res: int):
    """The student's (preset student-cpu, ROI ``res``) forward + a loss on its pose outputs + backward on
    a random batch of its inputs: the ratio's denominator. Returns the step as a callable."""
    from training.config import resolve
    from training.modalities import random_inputs
    from training.models import build_model

    cfg = resolve("student-cpu", {"model.input_size": res, "model.output_size": res // 4}).model
    model = build_model(cfg).train()
    x = random_inputs(cfg.modality, batch, res, res // 4)

    def step():
        model.zero_grad(set_to_none=True)
        out = model(x, x["coords2d"], x["obj_index"], x["extent_m"])
        (out["rot6d"].square().mean() + out["site"].square().mean()).backward()

    return step


def reference_forward_backward_s(name: str, images: torch.Tensor, repeats: int) -> float:
    """A stand-in CNN (torchvision ``name``, random weights) timed like the student would be."""
    import torchvision

    model = getattr(torchvision.models, name)(num_classes=9)
    x = images.expand(-1, 3, -1, -1).contiguous()

    def step():
        model.zero_grad(set_to_none=True)
        model(x).square().mean().backward()

    return statistics.median(interleaved_times([step], repeats)[0])


def interleaved_times(fns, repeats: int) -> list[list[float]]:
    """Seconds of each of ``fns`` over ``repeats`` rounds that call them in turn (after one warm-up
    round), so that a slow spell of a shared machine hits every one alike."""
    for fn in fns:
        fn()
    out: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, times in zip(fns, out, strict=True):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return out


def crop_batch(batch: int, res: int, diameter_mm: float, rng: np.random.Generator):
    """Random poses ~500 mm away and the K_crop of a ROI of 1.5 x the projected diameter around each."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(batch, random_state=rng.integers(2**31)).as_matrix()
    t = np.column_stack(
        [rng.uniform(-60, 60, batch), rng.uniform(-50, 50, batch), rng.uniform(450, 550, batch)]
    )
    uv = (t @ K_FULL.T)[:, :2] / t[:, 2:]
    side = 1.5 * K_FULL[0, 0] * diameter_mm / t[:, 2]
    K = np.stack([crop_intrinsics(K_FULL, c + rng.normal(0, 3, 2), s, res) for c, s in zip(uv, side)])
    return (torch.tensor(R, dtype=torch.float32), torch.tensor(t, dtype=torch.float32), torch.tensor(K))


def renderer_step(renderer: DiffRenderer, R, t, K, res: int):
    """Render + mask and physics losses + backward into (R, t), as a callable."""
    B = R.shape[0]
    rho = torch.full((B, res, res), 0.2)
    target = torch.zeros(B, res, res)
    target[:, res // 4 : 3 * res // 4, res // 4 : 3 * res // 4] = 1.0
    Rp, tp = R.clone().requires_grad_(True), t.clone().requires_grad_(True)

    def step():
        out = renderer.render(Rp, tp, K, (res, res))
        loss = (out.mask - target).abs().mean() + physics_dop(
            rho, out.normals_cam, K, 1.5, out.interior
        ).mean()
        loss.backward()
        Rp.grad = tp.grad = None

    return step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--res", type=int, default=64)
    ap.add_argument("--spp", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--threads", type=int, default=2, help="Dr.Jit and torch threads")
    ap.add_argument("--subdiv", type=int, default=4, help="icosphere subdivisions of the ellipsoid")
    ap.add_argument(
        "--reference", default=None, help="torchvision model as a stand-in student, e.g. resnet18"
    )
    args = ap.parse_args()

    import drjit as dr

    dr.set_thread_count(args.threads)
    torch.set_num_threads(args.threads)
    # a procedural mesh: the benchmark needs no dataset
    mesh = trimesh.creation.icosphere(args.subdiv, radius=1.0)
    mesh = trimesh.Trimesh(mesh.vertices * [40.0, 30.0, 20.0], mesh.faces)
    diameter = float(np.linalg.norm(mesh.bounds[1] - mesh.bounds[0]))
    renderer = DiffRenderer(mesh.vertices, mesh.faces, mesh.vertex_normals, spp=args.spp)
    R, t, K = crop_batch(args.batch, args.res, diameter, np.random.default_rng(0))
    render = renderer_step(renderer, R, t, K, args.res)
    t0 = time.perf_counter()
    render()
    first = time.perf_counter() - t0
    t_render, t_student = interleaved_times([render, student_step(args.batch, args.res)], args.repeats)
    med, student = statistics.median(t_render), statistics.median(t_student)
    ratio = statistics.median(r / s for r, s in zip(t_render, t_student, strict=True))
    print(
        f"renderer fwd+bwd: {args.batch} crops of {args.res}x{args.res}, 80 x 60 x 40 mm ellipsoid "
        f"({len(mesh.faces)} faces), spp {args.spp}, {args.threads} threads ({renderer.variant})"
    )
    print(f"  median {med * 1e3:.1f} ms ({med / args.batch * 1e3:.1f} ms per crop); first call {first:.2f} s")
    print(
        f"  student (student-cpu) fwd+bwd {student * 1e3:.1f} ms, run in turn with the renderer; "
        f"ratio renderer/student {ratio:.2f} (median of {args.repeats} rounds; target <= 2)"
    )
    images = torch.rand(args.batch, 1, args.res, args.res)
    if args.reference:
        ref = reference_forward_backward_s(args.reference, images, args.repeats)
        print(
            f"  stand-in {args.reference} (not the student) fwd+bwd {ref * 1e3:.1f} ms; "
            f"ratio renderer/{args.reference} {med / ref:.2f}"
        )


if __name__ == "__main__":
    main()
