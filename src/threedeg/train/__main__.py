"""`python -m threedeg.train ARGS` is `threedeg train ARGS`: what torchrun starts in each process, by
`threedeg train --nproc N` or directly (`torchrun --nproc-per-node N -m threedeg.train DIR... --out MODEL`)."""

import sys

from threedeg.cli import app


def main() -> None:
    app(args=["train", *sys.argv[1:]], prog_name="threedeg")  # its usage: `threedeg train`, the same arguments


if __name__ == "__main__":
    main()
