"""deploy/Dockerfile, read without a Docker engine: the versions it pins agree with pyproject.toml and
the Makefile, it installs what the renderer needs, copies only paths that exist, runs as non-root;
.dockerignore keeps secrets and local state out of the build context."""

from __future__ import annotations

import fnmatch
import os
import re
import subprocess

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


def test_builds_from_no_registry_but_the_base_images_and_package_indexes():
    """No `# syntax=` line (BuildKit would pull that frontend from Docker Hub), every FROM a build
    argument or an earlier stage, uv from PyPI (pinned) rather than its ghcr.io image, and the indexes
    build arguments with the public ones as defaults."""
    first = DOCKERFILE.lstrip().splitlines()[0]
    assert not re.match(r"#\s*syntax\s*=", first, re.I), first
    assert not re.search(r"^#\s*(syntax|escape|check)\s*=", DOCKERFILE, re.M), "no parser directives"
    stages = set()
    for line in instructions("FROM"):
        image, *rest = line.split()
        assert re.fullmatch(r"\$\{\w+\}", image) or image in stages, f"FROM {image}: a fixed image or registry"
        if rest:
            stages.add(rest[-1])
    for copy in instructions("COPY"):
        if copy.startswith("--from="):
            assert copy.split()[0][len("--from="):] in stages, copy
    a = args()
    assert a["PIP_IMAGE"] == a["BASE_IMAGE"] == "python:3.11-slim-bookworm"
    assert a["PACKAGE_INDEX_URL"] == "https://pypi.org/simple" and re.fullmatch(r"\d+\.\d+\.\d+", a["UV_VERSION"])
    assert any('"uv==${UV_VERSION}"' in run and "pip install" in run for run in instructions("RUN"))
    code = "\n".join(line for line in DOCKERFILE.splitlines() if not line.lstrip().startswith("#"))
    assert "ghcr.io" not in code and "docker.io" not in code


def test_every_download_can_trust_an_extra_ca_given_as_a_build_secret():
    """pip and uv reach the indexes in RUN steps that mount the optional `extra_ca` secret and run
    under deploy/with-extra-ca.sh, which adds it to the trusted CAs for that step only."""
    downloads = [run for run in instructions("RUN") if re.search(r"\b(pip|uv)( pip)? (install|venv)\b", run)]
    assert len(downloads) == 4  # uv itself, the venv (a standalone Python where the base has none), torch, the rest
    for run in downloads:
        assert "--mount=type=secret,id=extra_ca" in run and "with-extra-ca " in run, run
        assert "--mount=type=bind,source=deploy/with-extra-ca.sh," in run, run


def test_with_extra_ca_trusts_the_secret_for_one_step_and_keeps_its_status(tmp_path):
    script = DEPLOY / "with-extra-ca.sh"
    secret = tmp_path / "extra_ca"
    secret.write_text("-----BEGIN CERTIFICATE-----\nproxy\n-----END CERTIFICATE-----\n")
    show = 'cat "$SSL_CERT_FILE"; echo "$PIP_CERT" > "$0.where"; exit 3'
    env = {"PATH": os.environ["PATH"], "EXTRA_CA_SECRET": str(secret)}
    with_ca = subprocess.run(["sh", str(script), "sh", "-c", show, str(tmp_path / "step")], capture_output=True,
                             text=True, env=env)
    assert with_ca.returncode == 3, with_ca.stderr
    assert with_ca.stdout.endswith(secret.read_text()) and len(with_ca.stdout) > len(secret.read_text()), \
        "the system's CAs, then the extra one"
    bundle = (tmp_path / "step.where").read_text().strip()
    assert bundle and not os.path.exists(bundle), "the joined bundle is removed after the step"
    secret.unlink()
    without = subprocess.run(["sh", str(script), "sh", "-c", 'echo "${PIP_CERT:-none}"'], capture_output=True,
                             text=True, env=env)
    assert without.returncode == 0 and without.stdout.strip() == "none"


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
    for source in re.findall(r"--mount=type=bind,source=([^,\s]+)", DOCKERFILE):
        assert (REPO / source).is_file(), source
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


def test_every_package_of_the_project_is_in_the_image():
    """Each top-level package pyproject.toml installs is stubbed for the dependency layer's editable
    install and copied in whole: a package left out would import on a checkout and fail in the image."""
    import tomllib

    include = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]["include"]
    packages = [p.rstrip("*") for p in include]
    copied = {copy.split()[0] for copy in instructions("COPY") if not copy.startswith("--")}
    stub_loop = next(run for run in instructions("RUN") if "touch $p/__init__.py" in run)
    for package in packages:
        assert package in copied, f"{package} is not copied into the image"
        assert package in stub_loop, f"{package} has no stub for the editable install"
