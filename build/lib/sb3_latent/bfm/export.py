"""``python -m sb3_latent.bfm.export CHECKPOINT OUT``: export a training checkpoint for shipping
(the frozen model and its inference buffer, without the trainer's state)."""

from sb3_latent.bfm.pretrained import export_model
from sb3_latent.cli import ArgumentParser, run_cli


def main(argv: list[str] | None = None) -> None:
    parser = ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", help="a checkpoint folder, e.g. runs/fb/checkpoint")
    parser.add_argument(
        "out",
        help="where to write the frozen model, e.g. sb3_latent/pretrained/pointmass_maze_fb: a new or empty folder, or an "
        "exported model to replace with --overwrite",
    )
    parser.add_argument(
        "--inference-buffer-size",
        type=int,
        default=None,
        metavar="N",
        help="keep N inference-buffer rows (uniform, seed 0) for a smaller folder",
    )
    parser.add_argument("--overwrite", action="store_true", help="replace the exported model that OUT holds")
    args = parser.parse_args(argv)
    print(f"exported to {export_model(args.checkpoint, args.out, args.inference_buffer_size, args.overwrite)}")


if __name__ == "__main__":
    run_cli(main)
