"""Accuracy of the NMPC's prediction over one 10 ms stage against CVODES, by substeps.

Usage::

    python benchmarks/nmpc_prediction.py [--out FILE]

Not a timing: the table gives the largest taut-law tension error of one stage
(:func:`mpc.nmpc.prediction_error`, 5 seeded states near the nod reference) and its
ratio to the single-step rule's, measured in the same run.
"""

from __future__ import annotations

import argparse

from common import emit, machine_line, markdown_table

from cpppms_ocp import CpppmsModel
from mpc.nmpc import prediction_error


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    model = CpppmsModel()
    errors = {n: prediction_error(model, n) for n in (1, 2, 4, 8)}
    rows = [[n, f"{e:.3f}", f"{e / errors[1]:.3f}"] for n, e in errors.items()]
    table = markdown_table(["substeps", "max tension error (N)", "ratio to 1 substep"], rows)
    emit(f"One 10 ms prediction stage against CVODES\n{machine_line()}\n\n{table}", args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
