"""The local-data proof: the prover's check against coils-check's replay of its proof, per bundled
model, side by side in one run.

    PYTHONPATH=. python bench/replay.py [--systems vanderpol pendulum bicycle]

For each committed ``reports/NAME`` model whose certificate holds a local-data proof: the seconds
of the ``local_data`` check (the prover, one BLAS thread, as ``coils-verify`` runs it on a worker)
and of ``checker._data.replay_local_data`` on the committed proof (the checker), the cells of the
proof and the boxes the checker evaluated (a box the checker's own bound cannot decide is split in
2^n). The load average is printed before and after: measure on a quiet machine before quoting a
figure.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from checker._data import replay_local_data  # noqa: E402
from coils.checkpoint import load_checkpoint  # noqa: E402
from verify._certify import resolve_dataset  # noqa: E402
from verify._settings import VerifySettings  # noqa: E402
from verify.arithmetic import model_spec  # noqa: E402
from verify.checks._local_data import local_data_check  # noqa: E402

SYSTEMS = ("vanderpol", "pendulum", "bicycle")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--systems", nargs="+", default=list(SYSTEMS), choices=SYSTEMS)
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"load average before: {os.getloadavg()}")
    print("| model | local_data check (prover) | replay (coils-check) | cells | boxes replayed |")
    print("|---|---|---|---|---|")
    for name in args.systems:
        folder = ROOT / "reports" / name
        if not (folder / "certificate.local_data.proof.npy").is_file():
            print(f"| {name} | no local-data proof | | | |")
            continue
        checkpoint = load_checkpoint(folder / "model.pt")
        model = checkpoint.model.double()
        data, _ = resolve_dataset(checkpoint, None)
        start = time.perf_counter()
        local_data_check(model, model_spec(model), model.system, data, VerifySettings())
        prover = time.perf_counter() - start
        start = time.perf_counter()
        replayed = replay_local_data(folder / "certificate.json", folder / "model.pt", model.system)
        checker = time.perf_counter() - start
        outcome = "" if replayed.accepted else f" (not replayed: {replayed.failures[0]})"
        print(f"| {name} | {prover:.1f} s | {checker:.1f} s{outcome} | {replayed.cells} | {replayed.boxes} |", flush=True)
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
