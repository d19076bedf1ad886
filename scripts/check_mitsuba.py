"""Verify that Mitsuba's llvm_ad_spectral_polarized variant renders polarised light (set-up check).

Renders a 16x16 smooth glass sphere with the stokes integrator and checks that the image is finite
and polarised. Exits non-zero with advice when the LLVM backend is unusable.
"""

import sys


def main() -> int:
    try:
        import drjit as dr
        import mitsuba as mi
    except ImportError as e:
        print(f"check: mitsuba/drjit not importable ({e}); run the set-up again", file=sys.stderr)
        return 1
    try:
        mi.set_variant("llvm_ad_spectral_polarized")
        scene = mi.load_dict(
            {
                "type": "scene",
                "integrator": {"type": "stokes", "integrator": {"type": "path", "max_depth": 2}},
                # a smoke test of the JIT back-end: default field of view and filter
                "sensor": {"type": "perspective", "film": {"type": "hdrfilm", "width": 16, "height": 16}},
                "sphere": {"type": "sphere", "center": [0, 0, 4], "bsdf": {"type": "dielectric"}},
                "light": {"type": "constant"},
            }
        )
        img = mi.TensorXf(mi.render(scene, spp=4)).numpy()
    except Exception as e:  # noqa: BLE001 - any backend failure gets the same advice
        print(f"check: Mitsuba's LLVM backend failed: {e}", file=sys.stderr)
        advice = (
            "       It needs libLLVM >= 19: run scripts/setup_system.sh (apt-get install libllvm19),\n"
            "       or set DRJIT_LIBLLVM_PATH=/path/to/libLLVM-19.so"
        )
        print(advice, file=sys.stderr)
        return 1
    import numpy as np

    s0, s1 = img[..., 3], img[..., 6]
    if not (np.all(np.isfinite(img)) and s0.max() > 0 and np.abs(s1).max() > 1e-4):
        print("check: Mitsuba rendered, but the result is not a polarised image", file=sys.stderr)
        return 1
    print(f"check: mitsuba {mi.__version__} / drjit {dr.__version__}: llvm_ad_spectral_polarized renders")
    return 0


if __name__ == "__main__":
    sys.exit(main())
