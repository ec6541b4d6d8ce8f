"""The runtime imports and runs the bundled models with torch blocked from import (and with no
network: a connection attempt fails the run)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

from conftest import REPO

SCRIPT = textwrap.dedent(r'''
    import importlib, pkgutil, sys

    class BlockTorch:
        """Meta path finder that makes any import of torch (or its satellites) fail."""
        blocked = ("torch", "torchvision", "torchaudio")
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in self.blocked:
                raise ImportError(f"torch is blocked in this test: {name}")
            return None

    sys.meta_path.insert(0, BlockTorch())

    import socket  # nothing is ever downloaded: any connection attempt fails the test
    def no_network(*args, **kwargs):
        raise SystemExit("the runtime tried to open a network connection")
    socket.socket.connect = no_network
    socket.create_connection = no_network
    try:
        import torch  # noqa: F401
    except ImportError:
        pass
    else:
        raise SystemExit("the blocker did not block torch")

    import texfusion_rt, texfusion_rt.cli
    names = []
    for pkg in (texfusion_rt, texfusion_rt.cli):
        for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
            if info.name.startswith("texfusion_rt.export"):
                continue  # the exporter is the one torch-side part, by design
            names.append(info.name)
    for name in sorted(set(names)):
        importlib.import_module(name)
    print("imported", len(names), "modules")

    import numpy as np
    from texfusion_rt.models import load_model
    m = load_model(sys.argv[1], provider="cpu", threads=2)
    emb = m.encode_text(["a wooden chair, front view", ""])
    assert emb.shape == (2, 77, m.hidden_size)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 4, 16, 16), dtype=np.float32)
    d = rng.uniform(-1, 1, (2, 1, 16, 16)).astype(np.float32)
    eps = m.make_denoiser("joint")(x, 981, d, ["a chair, front view", "a chair, side view"])
    img = m.vae_decode(x - eps)
    assert eps.shape == (2, 4, 16, 16) and img.shape == (2, 3, 128, 128)
    assert np.isfinite(eps).all() and np.isfinite(img).all()
    c = load_model(sys.argv[2], provider="cpu", threads=2)
    eps2 = c.make_denoiser("guess")(x, 981, d, ["a chair, front view", "a chair, side view"])
    assert eps2.shape == (2, 4, 16, 16) and np.isfinite(eps2).all()
    assert not any(k.split(".")[0] == "torch" for k in sys.modules)
    print("ran bundled model without torch")
''')


def test_runtime_without_torch():
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(REPO / "models" / "tiny-sd2-depth"),
                        str(REPO / "models" / "tiny-sd15-controlnet-depth")],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ran bundled model without torch" in r.stdout
    n = int(r.stdout.split("imported", 1)[1].split()[0])
    assert n >= 8  # errors, cameras, models.*, guidance, cli.*, ...
