"""``attclf contact-sheet``: a PNG grid of random camera scenes, with each scene's factors."""

from __future__ import annotations

from attclf.commands._output import writable_file
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.sim.contact_sheet import ContactSheetConfig, make_sheet


def main(argv: list[str] | None = None) -> int:
    import imageio.v3 as iio

    parser = ArgumentParser(prog="attclf contact-sheet", description=__doc__)
    add_dataclass_args(parser, ContactSheetConfig)
    cfg = dataclass_from_args(parser.parse_args(argv), ContactSheetConfig)
    writable_file(cfg.out, "--out")
    sheet, factors = make_sheet(cfg)
    iio.imwrite(cfg.out, sheet)
    for k, f in enumerate(factors):
        r, c = divmod(k, cfg.cols)
        print(f"[{r},{c}] " + " ".join(f"{key}={val}" for key, val in f.items()))
    print(f"wrote {cfg.out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0
