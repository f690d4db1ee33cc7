"""``attclf contact-sheet``: a PNG grid of random camera scenes, with each scene's factors."""

from __future__ import annotations

from pathlib import Path

from attclf.atomic import write_bytes
from attclf.commands._output import OutputError, writable_file
from attclf.config import ArgumentParser, add_dataclass_args, dataclass_from_args
from attclf.sim.contact_sheet import ContactSheetConfig, make_sheet

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: Scenes on one sheet at most (each is one render, about 0.1-0.3 s).
MAX_CELLS = 400


def main(argv: list[str] | None = None) -> int:
    import imageio.v3 as iio

    parser = ArgumentParser(prog="attclf contact-sheet", description=__doc__)
    add_dataclass_args(parser, ContactSheetConfig)
    cfg = dataclass_from_args(parser.parse_args(argv), ContactSheetConfig)
    writable_file(cfg.out, "--out")
    suffix = Path(cfg.out).suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise OutputError(f"--out {cfg.out!r}: name an image file ending in {', '.join(IMAGE_SUFFIXES)}")
    if cfg.rows * cfg.cols > MAX_CELLS:
        raise OutputError(f"--rows {cfg.rows} x --cols {cfg.cols} = {cfg.rows * cfg.cols} scenes; at most {MAX_CELLS} "
                          f"fit one sheet (each is a full render)")
    sheet, factors = make_sheet(cfg)
    write_bytes(cfg.out, iio.imwrite("<bytes>", sheet, extension=Path(cfg.out).suffix))
    for k, f in enumerate(factors):
        r, c = divmod(k, cfg.cols)
        print(f"[{r},{c}] " + " ".join(f"{key}={val}" for key, val in f.items()))
    print(f"wrote {cfg.out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0
