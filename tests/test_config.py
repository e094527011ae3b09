from dataclasses import dataclass, field

import pytest

from jpg.config import ConfigError, bounds, choices, config_hash, from_dict, load_toml, read_toml


@dataclass(frozen=True)
class Inner:
    n: int = field(default=3, metadata=bounds(1, 10))
    mode: str = field(default="a", metadata=choices("a", "b"))


@dataclass(frozen=True)
class Outer:
    x: float = 1.0
    pair: tuple[float, float] = (0.0, 1.0)
    inner: Inner = field(default_factory=Inner)


def test_defaults_and_values():
    cfg = from_dict(Outer, {"x": 2, "pair": [0.5, 0.7], "inner": {"n": 5, "mode": "b"}})
    assert cfg == Outer(x=2.0, pair=(0.5, 0.7), inner=Inner(n=5, mode="b"))
    assert isinstance(cfg.x, float)
    assert from_dict(Outer, {}) == Outer()


@pytest.mark.parametrize(
    "data, words",
    [
        ({"y": 1}, ["'y'", "not a known key", "x"]),
        ({"inner": {"bogus": 1}}, ["'inner.bogus'", "not a known key"]),
        ({"x": "fast"}, ["'x'", "number", "'fast'"]),
        ({"x": float("nan")}, ["'x'", "finite"]),
        ({"pair": [1.0]}, ["'pair'", "list of 2"]),
        ({"inner": {"n": 11}}, ["'inner.n'", "[1, 10]", "11"]),
        ({"inner": {"n": 2.5}}, ["'inner.n'", "integer"]),
        ({"inner": {"n": True}}, ["'inner.n'", "integer"]),
        ({"inner": {"mode": "c"}}, ["'inner.mode'", "'a', 'b'"]),
        ({"inner": 3}, ["'inner'", "table"]),
    ],
)
def test_errors_name_the_key_and_the_expectation(data, words):
    with pytest.raises(ConfigError) as e:
        from_dict(Outer, data, source="f.toml")
    msg = str(e.value)
    assert msg.startswith("f.toml")
    for w in words:
        assert w in msg


def test_load_toml_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("x = 1\n[inner]\nn = 'three'\n")
    with pytest.raises(ConfigError, match=r"bad\.toml.*inner\.n.*integer"):
        load_toml(Outer, p)
    p.write_text("x = = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_toml(Outer, p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_toml(Outer, tmp_path / "missing.toml")


def test_a_base_file_is_updated_table_by_table(tmp_path):
    (tmp_path / "a.toml").write_text("x = 2.0\npair = [0.1, 0.2]\n[inner]\nn = 4\nmode = 'b'\n")
    sub = tmp_path / "sub"
    sub.mkdir()
    # relative to the file's own folder; a table merges key by key, a list replaces
    (sub / "b.toml").write_text("base = '../a.toml'\npair = [0.3, 0.4]\n[inner]\nn = 7\n")
    assert load_toml(Outer, sub / "b.toml") == Outer(x=2.0, pair=(0.3, 0.4), inner=Inner(n=7, mode="b"))
    (tmp_path / "c.toml").write_text("base = 'sub/b.toml'\nx = 5\n")  # a base's base
    assert load_toml(Outer, tmp_path / "c.toml") == Outer(x=5.0, pair=(0.3, 0.4), inner=Inner(n=7, mode="b"))
    assert "base" not in read_toml(tmp_path / "c.toml")
    # an unknown key is still refused, and the error names the file and its bases, where it may lie
    (tmp_path / "bad_base.toml").write_text("[inner]\nbogus = 1\n")
    (tmp_path / "d.toml").write_text("base = 'bad_base.toml'\nx = 3\n")
    with pytest.raises(
        ConfigError, match=r"d\.toml \(with its base .*bad_base\.toml\): 'inner\.bogus'.*not a known key"
    ):
        load_toml(Outer, tmp_path / "d.toml")
    (tmp_path / "e.toml").write_text("[inner]\nn = 'four'\n")
    with pytest.raises(ConfigError, match=r"e\.toml: 'inner\.n'"):  # no base: the file alone
        load_toml(Outer, tmp_path / "e.toml")


def test_a_bad_base_is_refused(tmp_path):
    (tmp_path / "a.toml").write_text("base = 'missing.toml'\n")
    with pytest.raises(ConfigError, match=r"a\.toml: 'base' is 'missing\.toml', but .*missing\.toml does not exist"):
        load_toml(Outer, tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text("base = 3\n")
    with pytest.raises(ConfigError, match=r"b\.toml: 'base' must be the path of another TOML file, got 3"):
        load_toml(Outer, tmp_path / "b.toml")
    (tmp_path / "c.toml").write_text("base = 'd.toml'\n")
    (tmp_path / "d.toml").write_text("base = 'c.toml'\n")
    with pytest.raises(ConfigError, match=r"'base' makes a cycle: .*c\.toml -> .*d\.toml -> .*c\.toml"):
        load_toml(Outer, tmp_path / "c.toml")
    (tmp_path / "e.toml").write_text("base = 'e.toml'\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_toml(Outer, tmp_path / "e.toml")


def test_hash_is_stable_and_content_sensitive():
    assert config_hash(Outer()) == config_hash(from_dict(Outer, {}))
    assert config_hash(Outer()) != config_hash(Outer(x=1.5))


@pytest.mark.parametrize(
    "text, words",
    [
        ("x = " + "[" * 2000 + "]" * 2000 + "\n", "nested too deeply|not valid TOML"),
        ("name = 'caf\xe9'\n", "not UTF-8"),
    ],
    ids=["deep arrays", "Latin-1"],
)
def test_a_hostile_toml_file_is_a_config_error(tmp_path, text, words):
    path = tmp_path / "r.toml"
    path.write_bytes(text.encode("latin-1"))
    with pytest.raises(ConfigError, match=words):
        read_toml(path)


def test_a_long_base_chain_is_refused(tmp_path):
    """1,200 files, each the base of the one before: a RecursionError on 2c54bda."""
    for i in range(1200):
        (tmp_path / f"r{i}.toml").write_text(f'base = "r{i + 1}.toml"\n' if i < 1199 else "x = 1\n")
    with pytest.raises(ConfigError, match="a chain of more than"):
        read_toml(tmp_path / "r0.toml")
