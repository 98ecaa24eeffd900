"""What the exploration scripts here share: their command line over the validation persons."""

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "trainer"))
from sdrgain import cli  # noqa: E402


def parse(doc: str, model: bool = True, extra=None) -> argparse.Namespace:
    """--data, --split-seed, --val-fraction, --val-seed (what `cli.fit_split` reads), --model
    (the shipped default model unless given) when `model`, and whatever `extra(parser)` adds;
    the description is the first paragraph of `doc`."""
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    cli.data_options(ap)
    cli.split_options(ap)
    if model:
        ap.add_argument("--model", type=Path, default=ROOT / "models" / "sdr-gain-coco")
    if extra:
        extra(ap)
    return ap.parse_args()
