"""deploy/Dockerfile, read without a Docker engine: the versions it pins agree with pyproject.toml and
the Makefile, it installs what the renderer needs, copies only paths that exist, runs as non-root;
.dockerignore keeps secrets and local state out of the build context."""

from __future__ import annotations

import fnmatch
import re

from deploy_helpers import DEPLOY, REPO, makefile_variable, pyproject_pin

DOCKERFILE = (DEPLOY / "Dockerfile").read_text()


def args() -> dict[str, str]:
    """ARG NAME=default of the Dockerfile (the last one wins, as in a build)."""
    return dict(re.findall(r"^ARG (\w+)=(\S+)$", DOCKERFILE, re.M))


def instructions(keyword: str) -> list[str]:
    """The arguments of every `keyword` instruction, continuation lines joined."""
    joined = re.sub(r"\\\n\s*", " ", DOCKERFILE)
    return [line[len(keyword) + 1:].strip() for line in joined.splitlines() if line.startswith(keyword + " ")]


def test_versions_agree_with_pyproject_and_makefile():
    a = args()
    assert a["RAY_VERSION"] == pyproject_pin("ray")
    assert f"torch=={a['TORCH_VERSION']}" == makefile_variable("TORCH_PIN")
    assert a["BASE_IMAGE"].startswith("python:3.11-") and a["PYTHON_VERSION"] == "3.11"
    assert a["TORCH_INDEX_URL"] == "https://download.pytorch.org/whl/cpu"
    assert any('"ray[default]==${RAY_VERSION}"' in run and "-e ." in run for run in instructions("RUN"))


def test_base_image_is_a_build_argument():
    froms = instructions("FROM")
    assert froms[-1] == "${BASE_IMAGE}", "the final stage's base is chosen at build time (CPU or CUDA)"


def test_the_renderers_gl_libraries_are_installed():
    # the tests' own Redis and Prometheus are not part of the image
    makefile = set(makefile_variable("APT_PACKAGES").split()) - {"redis-server", "prometheus"}
    (apt,) = [run for run in instructions("RUN") if "apt-get install" in run]
    assert makefile <= set(apt.split()), makefile - set(apt.split())
    env = " ".join(instructions("ENV"))
    assert "MUJOCO_GL=egl" in env and "PYOPENGL_PLATFORM=egl" in env


def test_runs_as_a_non_root_user():
    users = instructions("USER")
    assert users and users[-1] not in ("root", "0")
    assert re.search(rf"useradd .*--uid \${{USER_UID}} .*{users[-1]}", " ".join(instructions("RUN")))
    assert int(args()["USER_UID"]) >= 1000


def test_copied_paths_exist_and_secrets_are_ignored():
    for copy in instructions("COPY"):
        if copy.startswith("--from"):
            continue
        *sources, _dest = copy.split()
        for source in sources:
            assert (REPO / source).exists(), source
    ignored = [line.strip() for line in (REPO / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#")]

    def excluded(path: str) -> bool:
        verdict = False
        for pattern in ignored:
            negate = pattern.startswith("!")
            if fnmatch.fnmatch(path, pattern.lstrip("!")) or fnmatch.fnmatch(path, pattern.lstrip("!") + "/*"):
                verdict = not negate
        return verdict

    for path in (".env", ".env.local", ".git/config", ".venv/bin/python", "runs/x/checkpoint.pt"):
        assert excluded(path), path
    for path in ("pyproject.toml", "vgaifoso_core/config.py", "services/cli.py", "configs/main.toml",
                 "experts/Hopper-v5/policy.pt"):
        assert not excluded(path), path
