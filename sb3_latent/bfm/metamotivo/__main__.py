"""``python -m sb3_latent.bfm.metamotivo``: :func:`sb3_latent.bfm.metamotivo.cli.main`."""

from sb3_latent.bfm.metamotivo.cli import main
from sb3_latent.cli import run_cli

if __name__ == "__main__":
    run_cli(main)
