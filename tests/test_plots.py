"""jpg.plots: headless figures, written where asked and closed."""

import matplotlib.pyplot as plt

from jpg import plots


def test_save_writes_a_png_in_a_new_folder_and_closes_the_figure(tmp_path):
    fig, ax = plots.subplots(1, 2, figsize=(4, 2))
    assert len(ax) == 2 and plt.get_backend().lower() == "agg"  # no display needed
    ax[0].plot([0, 1], [1, 0])
    path = tmp_path / "a" / "b" / "fig.png"
    plots.save(fig, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 500
    assert fig.number not in plt.get_fignums()
