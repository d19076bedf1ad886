"""Benchmark: one 612x512 four-angle RGB frame -> Stokes, DoLP, AoLP and the three normal priors.

Side by side in one run:
  ours        polarimetry (closed-form inverses, torch kernels, numpy in / numpy out): eager
              (the public functions one by one) and compiled (``frame_features(compile=True)``:
              the same cores fused by torch.compile; the one-off compile time is printed)
  (a) PPP-Net our re-implementation of the reference method (per-pixel least squares with
              numpy lstsq, 1000-entry theta tables inverted with scipy interp1d, the specular
              table split at Brewster's angle)
  (b) polanalyser  Stokes + DoLP + AoLP only (what it covers)

Prints the time of each, the ratios, and the accuracy of each method against the exact forward
model the frame was synthesised from (theta in rad; AoLP only where DoLP is above noise).

    python benchmarks/priors.py [--repeats 21] [--threads N]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

import polarimetry as pol

H, W = 512, 612
ANGLES = [0.0, 45.0, 90.0, 135.0]
ETA = 1.5


def synth_frame(dtype=np.float32):
    """An analytic frame: smooth zenith/azimuth fields, diffuse left half, specular right half."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    theta = np.deg2rad(2.0 + 83.0 * (0.5 + 0.5 * np.sin(u / 97.0) * np.cos(v / 71.0)))
    alpha = np.mod(np.arctan2(v - H / 2, u - W / 2) + 0.3 * np.sin(u / 50.0), np.pi)
    diffuse = u < W / 2
    rho = np.where(diffuse, pol.rho_diffuse(theta, ETA), pol.rho_specular(theta, ETA))
    phi = np.mod(np.where(diffuse, alpha, alpha + np.pi / 2), np.pi)
    albedo = np.array([0.8, 0.5, 0.3])
    s0 = (0.6 + 0.3 * np.cos(v / 40.0))[..., None] * albedo  # (H, W, 3)
    S = np.stack([s0, s0 * (rho * np.cos(2 * phi))[..., None], s0 * (rho * np.sin(2 * phi))[..., None]])
    I = pol.intensities_from_stokes(S, ANGLES)  # (4, H, W, 3)
    return I.astype(dtype), dict(theta=theta, rho=rho, phi=phi, diffuse=diffuse)


def grey(S):
    """Colour mean of a channels-last Stokes image (both methods use this; numpy's mean over a
    length-3 last axis is several times slower than the explicit sum)."""
    return (S[..., 0] + S[..., 1] + S[..., 2]) / 3.0


def ours(I):
    S = pol.stokes_from_intensities(I, ANGLES)  # (3, H, W, 3)
    rho, phi = pol.dolp(S), pol.aolp(S)
    priors = pol.normal_priors(grey(S), ETA)  # grey Stokes -> (n_d, n_s1, n_s2)
    return S, rho, phi, priors


def ours_compiled(I):
    """The same work through frame_features' fused torch.compile kernels (numpy in / numpy out)."""
    return pol.frame_features(I, ANGLES, ETA, compile=True)


def ours_zeniths(I):
    S = grey(pol.stokes_from_intensities(I, ANGLES))
    r = pol.dolp(S)
    return pol.zenith_diffuse(r, ETA), *pol.zenith_specular(r, ETA)


class PPPNetReference:
    """Re-implementation of the PPP-Net physics (lib/physical_normals.py) from its description."""

    def __init__(self, eta=ETA, n=1000):
        from scipy.interpolate import interp1d

        th = np.linspace(0, np.pi / 2, n)
        s, c = np.sin(th), np.cos(th)
        rd = (
            (eta - 1 / eta) ** 2
            * s**2
            / (2 + 2 * eta**2 - (eta + 1 / eta) ** 2 * s**2 + 4 * c * np.sqrt(eta**2 - s**2))
        )
        rs = 2 * s**2 * c * np.sqrt(eta**2 - s**2) / (eta**2 - s**2 - eta**2 * s**2 + 2 * s**4)
        k = int(np.argmax(rs))
        kw = dict(bounds_error=False)
        self.f_d = interp1d(rd, th, fill_value=(0.0, np.pi / 2), **kw)
        self.f_s1 = interp1d(rs[: k + 1], th[: k + 1], fill_value=(0.0, th[k]), **kw)
        self.f_s2 = interp1d(rs[k:][::-1], th[k:][::-1], fill_value=(np.pi / 2, th[k]), **kw)

    @staticmethod
    def stokes(I):
        phi = np.deg2rad(ANGLES)
        A = np.stack([np.ones(4), np.cos(2 * phi), np.sin(2 * phi)], 1)  # I = x0 + x1 cos + x2 sin
        x = np.linalg.lstsq(A, I.reshape(4, -1), rcond=None)[0].reshape((3,) + I.shape[1:])
        rho = np.sqrt(x[1] ** 2 + x[2] ** 2) / x[0]
        aop = 0.5 * np.arctan2(x[2], x[1])
        return x, rho, aop

    def zeniths(self, rho):
        return self.f_d(rho), self.f_s1(rho), self.f_s2(rho)

    def __call__(self, I):
        x, rho, aop = self.stokes(I)
        xg = grey(x)
        rg = np.sqrt(xg[1] ** 2 + xg[2] ** 2) / xg[0]
        ag = 0.5 * np.arctan2(xg[2], xg[1])
        td, t1, t2 = self.zeniths(rg)

        def normal(theta, a):
            return np.stack([np.cos(a) * np.sin(theta), np.sin(a) * np.sin(theta), np.cos(theta)], -1)

        return x, rho, aop, (normal(td, ag), normal(t1, ag + np.pi / 2), normal(t2, ag + np.pi / 2))


def polanalyser_run(I):
    import polanalyser as pa

    # polanalyser wants the images stacked first and computes Stokes channels-last
    S = pa.calcStokes(I, np.deg2rad(ANGLES))
    return S, pa.cvtStokesToDoLP(S), pa.cvtStokesToAoLP(S)


def timeit(fn, *args, repeats):
    fn(*args)  # warm-up (kernel caches, imports)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn(*args)
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def angle_err(a, b):
    d = np.abs(np.mod(a - b, np.pi))
    return np.minimum(d, np.pi - d)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    I32, truth = synth_frame(np.float32)
    I64 = I32.astype(np.float64)
    ref = PPPNetReference()
    try:
        import polanalyser  # noqa: F401

        have_pa = True
    except ImportError:
        have_pa = False
        print("polanalyser not installed (pip install -e '.[bench]'): skipping (b)")

    t0 = time.perf_counter()
    ours_compiled(I32)  # compiles (once per shape / dtype)
    t_compile = time.perf_counter() - t0
    t_fused = timeit(ours_compiled, I32, repeats=args.repeats)
    t_ours32 = timeit(ours, I32, repeats=args.repeats)
    t_ours64 = timeit(ours, I64, repeats=args.repeats)
    t_ours_sdp = timeit(
        lambda x: (lambda S: (pol.dolp(S), pol.aolp(S)))(pol.stokes_from_intensities(x, ANGLES)),
        I32,
        repeats=args.repeats,
    )
    t_ref = timeit(ref, I32, repeats=max(3, args.repeats // 2))
    t_pa = timeit(polanalyser_run, I32, repeats=args.repeats) if have_pa else float("nan")

    print(f"frame {W}x{H} RGB, 4 angles, eta {ETA}; torch threads {torch.get_num_threads()}")
    print(f"{'method':44s} {'time [ms]':>10s} {'ratio':>10s}")
    print(f"{'ours float32: Stokes+DoLP+AoLP+3 priors':44s} {1e3 * t_ours32:10.1f} {'1.0':>10s}")
    print(
        f"{'ours float64: Stokes+DoLP+AoLP+3 priors':44s} {1e3 * t_ours64:10.1f} {t_ours64 / t_ours32:10.2f}"
    )
    print(f"{'(a) PPP-Net reference: same work':44s} {1e3 * t_ref:10.1f} {t_ref / t_ours32:10.1f}x slower")
    print(
        f"{'ours compiled (frame_features, compile=True)':44s} {1e3 * t_fused:10.1f} "
        f"{t_ours32 / t_fused:10.1f}x faster  (first call, compiling: {t_compile:.1f} s)"
    )
    print(f"{'ours float32: Stokes+DoLP+AoLP only':44s} {1e3 * t_ours_sdp:10.1f}")
    if have_pa:
        print(
            f"{'(b) polanalyser: Stokes+DoLP+AoLP':44s} {1e3 * t_pa:10.1f} {t_pa / t_ours_sdp:10.1f}x slower"
        )
    print(f"speed-up vs (a): eager {t_ref / t_ours32:.1f}x, compiled {t_ref / t_fused:.1f}x (target >= 20x)")
    if have_pa:
        print(f"speed-up vs (b): {t_pa / t_ours_sdp:.2f}x (target >= 1.5x)")

    # accuracy against the exact forward model (grey Stokes = the synthesised rho/phi: colour only scales)
    th, dif = truth["theta"], truth["diffuse"]
    tb = math.atan(ETA)
    spec1, spec2 = ~dif & (th < tb - 1e-3), ~dif & (th > tb + 1e-3)
    ok = truth["rho"] > 0.02
    print("\naccuracy vs exact (max abs error; theta in rad, AoLP in deg where DoLP > 0.02):")

    def report(name, td, t1, t2, phi):
        e = [np.abs(td - th)[dif].max(), np.abs(t1 - th)[spec1].max(), np.abs(t2 - th)[spec2].max()]
        e_phi = np.degrees(angle_err(phi, truth["phi"])[ok].max())
        print(f"  {name:16s} theta_d {e[0]:.2e}  theta_s1 {e[1]:.2e}  theta_s2 {e[2]:.2e}  AoLP {e_phi:.2e}")

    I64_exact, _ = synth_frame(np.float64)  # not rounded through float32
    for name, I in [("ours float64", I64_exact), ("ours float32", I32)]:
        report(name, *ours_zeniths(I), pol.aolp(pol.stokes_from_intensities(I, ANGLES))[..., 0])
    # compiled vs eager where both call the pixel valid (rounding can move a DoLP ~ 1 pixel across 1);
    # in float64 eager is the exact closed form (above), so this is the compiled kernel's own error
    for name, I in [("compiled float64", I64_exact), ("compiled float32", I32)]:
        f, e = ours_compiled(I), ours(I)
        both = f.valid & pol.normal_priors(grey(e[0]), ETA, return_valid=True)[3]
        dn = max(float(np.abs(a - b)[both].max()) for a, b in zip(f[3:6], e[3], strict=True))
        da = np.degrees(angle_err(f.aolp, e[2]).max())
        print(
            f"  {'ours ' + name:16s} vs eager: normals max |dn| {dn:.1e} "
            f"({int((~both).sum())} px invalid in either), AoLP {da:.1e} deg"
        )
    x, rho, aop = ref.stokes(I64_exact)
    xg = grey(x)
    report("(a) PPP-Net", *ref.zeniths(np.sqrt(xg[1] ** 2 + xg[2] ** 2) / xg[0]), aop[..., 0])
    if have_pa:
        S, _, a = polanalyser_run(I64_exact)
        e_phi = np.degrees(angle_err(a[..., 0], truth["phi"])[ok].max())
        print(f"  {'(b) polanalyser':14s} AoLP {e_phi:.2e}  (no zenith inversion)")


if __name__ == "__main__":
    main()
