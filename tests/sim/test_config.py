import pytest

from jpg.config import ConfigError
from jpg.sim.config import DEFAULT_SCENE, SceneConfig, load_scene


def test_clutter11_is_the_dataclass_defaults():
    # The env falls back to SceneConfig() when envs/ is not beside the package, so the
    # file and the defaults must say the same thing.
    assert load_scene(DEFAULT_SCENE) == SceneConfig()


def test_paper_scene_values():
    cfg = load_scene()
    assert cfg.blocks.count == 11
    assert cfg.push.box_m == (0.10, 0.10, 0.05)
    assert cfg.push.length_m == 0.05
    assert cfg.max_pushes == 5
    assert (cfg.camera.width, cfg.camera.height) == (64, 64)


def test_smallest_block_spans_five_pixels():
    cfg = load_scene()
    assert cfg.blocks.narrow_m[0] / cfg.camera.floor_pixel_m >= 5


def test_narrow_side_fits_the_open_jaw():
    cfg = load_scene()
    jaw_m = 0.0069 + 0.372 * cfg.grasp.open_angle_rad  # measured tip opening
    assert cfg.blocks.narrow_m[1] + 0.04 <= jaw_m + 1e-9


@pytest.mark.parametrize(
    "text, words",
    [
        ("[blocks]\ncolour = 'red'\n", ["blocks.colour", "not a known key"]),
        ("[camera]\nwidth = 'wide'\n", ["camera.width", "integer"]),
        ("[push]\ndirection = 'sideways'\n", ["push.direction", "'radial', 'fixed'"]),
        ("[push]\nbox_m = [0.1, 0.1]\n", ["push.box_m", "list of 3"]),
        ("[camera]\nnear_m = 0.7\n", ["camera", "near_m < eye_height_m < far_m"]),
        ("max_pushes = -1\n", ["max_pushes", "[0, 50]"]),
    ],
)
def test_bad_scene_toml(tmp_path, text, words):
    p = tmp_path / "scene.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scene(p)
    for w in words:
        assert w in str(e.value)
    assert str(p) in str(e.value)
