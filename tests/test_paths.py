"""Names from users never escape the folder they are joined to.

Env ids and algorithm names become folder and file names (experts/<ENV>/, the demo cache, a sweep's
<root>/<env>/<algo>/...); run ids become the prefix of a run's Redis keys. Each goes through one
check (`paths.safe_name`, `store.check_run_id`) that refuses separators, `..` and the like with a
line naming the rule; the folders given whole (--out, --resume, a sweep's root) are the user's own
choice and are used as given.
"""

from __future__ import annotations

import random

import pytest

from services.replay.store import check_run_id
from vgaifoso_cli import commands as core_cli
from vgaifoso_demonstrators.experts import expert_path
from vgaifoso_core.paths import safe_name
from vgaifoso_experiments.sweep_spec import SpecError, load_spec, run_name

ESCAPES = ["..", ".", "../etc", "../../etc/passwd", "/etc/passwd", "/", "a/b", "a\\b", "a/../b", "a..b", "..a",
           ".hidden", "", " a", "a b", "a\n", "a\x00b", "-rf", "~root", "C:\\x", "x" * 129, "caf\u00e9", "a\u2215b"]
"""A separator or `..` in any form, or a character outside [A-Za-z0-9._-]: "a\\n" passed `re.match(...$)`."""


@pytest.mark.parametrize("name", ESCAPES, ids=repr)
def test_safe_name_refuses_what_could_leave_the_folder(name):
    with pytest.raises(ValueError, match=r"env id .* is not allowed: use 1 to 128 letters, digits.*no '/', no '\.\.'"):
        safe_name(name, "env id")


@pytest.mark.parametrize("name", ["InvertedPendulum-v5", "Hopper-v5", "vgaifo-so", "a", "a.b_c-1", "x" * 128])
def test_safe_name_keeps_ordinary_names(name):
    assert safe_name(name) == name


def test_every_accepted_name_is_one_component_inside_the_folder(tmp_path):
    """Over many random names built from the characters that matter, whatever safe_name accepts
    resolves to a direct child of the folder."""
    rng = random.Random(0)
    alphabet = "ab1./\\-_ \n:~"
    accepted = 0
    for _ in range(5000):
        name = "".join(rng.choice(alphabet) for _ in range(rng.randint(1, 6)))
        try:
            safe_name(name)
        except ValueError:
            continue
        accepted += 1
        assert (tmp_path / name).resolve().parent == tmp_path.resolve(), repr(name)
    assert accepted > 100  # the property was tested on names that pass, not only on refusals


def test_names_joined_under_a_folder_are_checked():
    with pytest.raises(ValueError, match="env id '../../etc' is not allowed"):
        expert_path("../../etc")
    with pytest.raises(ValueError, match="env id '/tmp/x' is not allowed"):
        expert_path("/tmp/x")
    with pytest.raises(ValueError, match="algo 'a/b' is not allowed"):
        run_name("Hopper-v5", "a/b", 10, 0)
    assert run_name("Hopper-v5", "gaifo", 10, 0) == "Hopper-v5/gaifo/demos10/seed0"


@pytest.mark.parametrize("env", ["../../outside", "/abs/path", "sub/dir"])
def test_a_sweep_refuses_env_ids_that_would_leave_its_root(tmp_path, env):
    spec = tmp_path / "s.toml"
    spec.write_text(f'root = "{tmp_path / "root"}"\nalgos = ["gaifo"]\nenvs = ["{env}"]\n')
    with pytest.raises(SpecError, match=rf"key 'envs': env id '{env}' is not allowed"):
        load_spec(spec)
    assert not (tmp_path / "root").exists()


def test_a_sweep_puts_every_run_inside_its_root(tmp_path):
    spec = tmp_path / "s.toml"
    spec.write_text(f'root = "{tmp_path / "root"}"\nalgos = ["gaifo", "vgaifo-so"]\nenvs = ["InvertedPendulum-v5"]\n'
                    'seeds = [0, 1]\n')
    loaded = load_spec(spec)
    dirs = [loaded.run_dir(*point) for point in loaded.points()]
    assert len(dirs) == 4
    for run_dir in dirs:
        assert run_dir.resolve().is_relative_to((tmp_path / "root").resolve())


@pytest.mark.parametrize("argv", [
    ["expert", "eval", "--env", "../../etc/passwd", "--episodes", "1"],
    ["expert", "train", "--env", "../experts-elsewhere"],
    ["demos", "record", "--env", "/tmp/x", "--episodes", "1", "--out", "{tmp}/d.npz"],
])
def test_the_command_refuses_them_in_one_line(argv, tmp_path, capsys):
    code = core_cli.main([arg.format(tmp=tmp_path) for arg in argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("vgaifoso: error: env id ") and "is not allowed" in err[0]
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("run_id", ["a:b", "a}b", "{a}", "a/b", "a*", "a b", "", "x" * 129, "a\n"])
def test_run_ids_cannot_reach_another_runs_redis_keys(run_id):
    """A run's keys are `vgaifoso:{<run id>}:...`: a brace, colon or glob character could name or
    match another run's keys."""
    with pytest.raises(ValueError, match="run_id must match"):
        check_run_id(run_id)
    assert check_run_id("3f9a0c1d2e4b") == "3f9a0c1d2e4b"


def test_a_path_is_not_an_env_id():
    """A run without --out goes to runs/<algo>-<env>-s<seed>-<time>: safe because the env id must be a
    registered Gymnasium id (make_env refuses anything else first) and the algo one of ALGORITHMS."""
    from vgaifoso_core.config import EnvConfig
    from vgaifoso_core.envs import make_env

    for env_id in ("../../etc", "/tmp/InvertedPendulum-v5", "InvertedPendulum-v5/.."):
        with pytest.raises(ValueError, match="unknown env id"):
            make_env(EnvConfig(id=env_id))
