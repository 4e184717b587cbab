"""The command line of Meta Motivo models: ``python -m sb3_latent.bfm.metamotivo`` (:func:`main`)."""

from __future__ import annotations

from pathlib import Path

from sb3_latent.bfm.checkpoint import CheckpointError, load_bfm
from sb3_latent.bfm.hub import HUB_INFERENCE_BUFFER, download_inference_buffer
from sb3_latent.bfm.metamotivo.inference_buffer import load_inference_buffer
from sb3_latent.bfm.pretrained import load_pretrained
from sb3_latent.cli import ArgumentParser


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_latent.bfm.metamotivo SOURCE --out FOLDER``: write a Meta Motivo model
    with ``--buffer-size`` rows of its inference buffer as one folder, ready for
    ``bfm=FOLDER`` (the latent envs, LoLA, ReLA, the zoo)."""

    parser = ArgumentParser(description=main.__doc__.split("\n")[0].strip("`"))
    parser.add_argument("source", help="a Meta Motivo folder or a Hub id (e.g. facebook/metamotivo-S-1)")
    parser.add_argument(
        "--buffer", default=None, help=f"an inference buffer file (default: the Hub release's {HUB_INFERENCE_BUFFER})"
    )
    parser.add_argument(
        "--buffer-size", type=int, default=100_000, help="rows drawn from it (Meta Motivo's evaluation uses 100,000)"
    )
    parser.add_argument("--out", required=True, help="the folder to write")
    args = parser.parse_args(argv)
    try:
        is_folder = Path(args.source).is_dir()
        model = load_bfm(args.source) if is_folder else load_pretrained(args.source)
        buffer = args.buffer
        if buffer is None:
            if is_folder:
                raise SystemExit(f"{args.source}: a folder has no default inference buffer: pass --buffer")
            buffer = download_inference_buffer(args.source)
        model.set_inference_buffer(load_inference_buffer(buffer, size=args.buffer_size))
        model.save(args.out)
    except CheckpointError as error:
        raise SystemExit(str(error)) from error
    print(f"wrote {args.out}: use it as bfm={args.out!r}")
