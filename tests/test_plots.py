"""The figure helpers' shortcuts (labctl/cli/plots.py) write what the general paths write."""

from __future__ import annotations

import csv
import io
import subprocess
import sys
from pathlib import Path

import numpy as np

from labctl.cli import plots

ROOT = Path(__file__).resolve().parents[1]


def _csv_writer_text(header, columns, comment="") -> str:
    """The CSV as csv.writer writes it value by value (the general path)."""
    fh = io.StringIO(newline="")
    for line in comment.splitlines():
        fh.write(f"# {line}\n")
    w = csv.writer(fh)
    w.writerow(header)
    for row in zip(*[np.asarray(c).ravel() for c in columns], strict=True):
        w.writerow([f"{v:.12g}" if isinstance(v, (float, np.floating)) else v for v in row])
    return fh.getvalue()


def test_numeric_csv_rows_are_csv_writers() -> None:
    rng = np.random.default_rng(0)
    cols = [np.linspace(0, 1, 40), rng.standard_normal(40) * 1e-9,
            np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e300, 5e-324, 1 / 3] * 5),
            np.arange(40) - 20, np.arange(40) % 3 == 0, np.arange(40).astype(np.uint8),
            rng.standard_normal(40).astype(np.float32), np.full((4, 10), 2.5)]
    header = ["t (s)", "a, b", 'quoted "x"', "i", "flag", "u8", "f32", "2-D"]
    got = plots.csv_text(header, cols, "a title\nsecond line")
    assert got == _csv_writer_text(header, cols, "a title\nsecond line")
    assert got.splitlines()[3].startswith("0,")
    # text columns (quoting) keep the general path
    mixed = [np.array(["a,b", "c"]), np.array([1.5, 2.5])]
    assert plots.csv_text(["s", "x"], mixed) == _csv_writer_text(["s", "x"], mixed)


def _step_like_figure(plt):
    x = np.linspace(0.0, 15.5, 3000)
    fig, axes = plt.subplots(2, 1, figsize=(5.6, 6.0), dpi=150, sharex=True, squeeze=False)
    axes[0, 0].plot(x, np.minimum(x, 3.0), "k--", label="reference")
    axes[0, 0].plot(x, np.minimum(x, 3.0) * (1 - np.exp(-x)), "-", label="position")
    axes[1, 0].plot(x, np.exp(-x) * np.sin(5 * x), ":", label="u")
    for ax in axes[:, 0]:
        ax.legend(fontsize=7)
        ax.grid(True, alpha=0.3)
    axes[0, 0].set_title(plots.wrapped("a step, " * 12), fontsize=9)
    return fig


def test_png_is_savefigs_and_needs_no_pyplot(tmp_path: Path) -> None:
    plt = plots.pyplot()
    out = plots.save(_step_like_figure(plt), tmp_path / "fast", "png", ["x"], [np.zeros(2)])
    fig = _step_like_figure(plt)
    fig.tight_layout()
    ref = io.BytesIO()
    fig.savefig(ref, format="png")
    assert out[0].read_bytes() == ref.getvalue()
    assert out[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a figure made and saved by labctl does not import pyplot (~0.1 s of every command)
    code = ("import sys\nfrom pathlib import Path\nfrom labctl.cli import plots\n"
            f"plots.curves(Path({str(tmp_path / 'c')!r}), 'png', [0.0, 1.0], "
            "[([0.0, 1.0], 'y')], xlabel='x', ylabel='y', title='t')\n"
            "print('matplotlib.pyplot' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         check=True)
    assert res.stdout.strip() == "False"
    assert (tmp_path / "c.png").stat().st_size > 1000
