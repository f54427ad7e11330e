"""Browser checks: what a person would open really renders, in headless Debian chromium.

1. a viser scene exported to one HTML file (no server) draws its point cloud and latent
   polylines with WebGL (software rendering in headless mode);
2. JupyterLab, started by ``make lab`` on 127.0.0.1 with a copy of
   ``notebooks/00_quickstart.ipynb``, shows the notebook (then the server, and the kernel it
   started, are stopped); as root (how CI and containers run: ``make lab`` adds
   ``--allow-root``) and, when the test runs as root, also as the unprivileged user ``nobody``;
3. in JupyterLab, driven over the DevTools protocol, a notebook cell shows the framed viser
   scene inline and another the rollout recording in rerun's inline viewer
   (``rerun-notebook``). ``UNILDR_SCREENSHOTS=1`` writes these screenshots to ``docs/img/``
   (small PNGs, committed); otherwise they stay in the test's temporary folder.

A screenshot counts as rendered when its pixel variance is above a threshold that a blank
page does not reach (checked by :func:`test_blank_page_is_blank`). Skipped only when no
chromium is installed; ``.ci/run`` installs it.
"""

import os
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed "
                                "(apt-get install chromium; .ci/run installs it when missing)")

ROOT = Path(__file__).resolve().parents[2]
MIN_VARIANCE = 5e-4          # grey-level variance; a blank page has ~0


def screenshot(url: str, out: Path, size=(900, 600), budget_ms: int = 8000) -> np.ndarray:
    """Load ``url`` in headless chromium and return the screenshot as (H, W, 3) floats in [0, 1]."""
    import matplotlib.image as mpimg

    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", "--no-first-run", "--disable-extensions", "--mute-audio",
           f"--user-data-dir={out.parent / (out.stem + '-profile')}", f"--window-size={size[0]},{size[1]}",
           f"--virtual-time-budget={budget_ms}", f"--screenshot={out}", url]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert out.exists(), f"chromium wrote no screenshot (rc {res.returncode}):\n{res.stderr[-2000:]}"
    img = mpimg.imread(out)[..., :3]
    assert img.shape[:2] == (size[1], size[0])
    return img


def grey_variance(img: np.ndarray) -> float:
    return float(img.mean(-1).var())


def coloured_share(img: np.ndarray) -> float:
    """Share of saturated pixels in the central half of the image (where the 3-D view draws)."""
    H, W, _ = img.shape
    c = img[H // 4: 3 * H // 4, W // 4: 3 * W // 4]
    return float(((c.max(-1) - c.min(-1)) > 0.25).mean())


def test_blank_page_is_blank(tmp_path):
    page = tmp_path / "blank.html"
    page.write_text("<!doctype html><html><body style='background:#fff'></body></html>")
    img = screenshot(page.as_uri(), tmp_path / "blank.png", size=(400, 300), budget_ms=500)
    assert grey_variance(img) < MIN_VARIANCE / 10 and coloured_share(img) == 0.0


def _scene_shot(tmp_path, name: str, framed: bool) -> np.ndarray:
    from unildr_lab.tasks.tabletop import TabletopEnv, point_cloud
    from unildr_lab.viz.scene_viser import add_latent_paths, add_scene, export_html, frame, serving

    scene = TabletopEnv().reset(1, "relay")
    cloud = point_cloud(scene, 512)
    with serving() as server:
        add_scene(server, scene, cloud)
        add_latent_paths(server, np.random.default_rng(0).normal(size=(4, 8, 3)) * 0.2)
        if framed:
            frame(server, cloud)
        page = export_html(server, tmp_path / f"{name}.html")
    img = screenshot(page.as_uri(), tmp_path / f"{name}.png")     # the server is gone: file only
    if coloured_share(img) == 0.0:    # on a loaded machine the WebGL scene can miss the budget
        img = screenshot(page.as_uri(), tmp_path / f"{name}-retry.png", budget_ms=30000)
    return img


def test_exported_viser_scene_renders(tmp_path):
    img = _scene_shot(tmp_path, "scene", framed=False)
    assert grey_variance(img) > MIN_VARIANCE
    assert coloured_share(img) > 1e-3, "no coloured pixels where the point cloud should be"


def test_framed_scene_fills_the_view(tmp_path):
    """viz.frame puts the camera on the table: far more of the view is scene than at viser's
    default camera (measured: about 10x the coloured pixels)."""
    default = coloured_share(_scene_shot(tmp_path, "default", framed=False))
    framed = coloured_share(_scene_shot(tmp_path, "framed", framed=True))
    assert framed > 3 * max(default, 1e-3), (framed, default)


def _wait_for(url: str, proc: subprocess.Popen, timeout: float = 90.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"jupyter lab exited with {proc.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise TimeoutError(f"jupyter lab did not answer {url} within {timeout} s")


class Lab:
    """``make lab`` on 127.0.0.1 with a fresh notebook folder and private Jupyter folders;
    ``user``: run it as that user (``runuser``, from root). The server and its kernels are
    stopped (SIGTERM to the process group) when the ``with`` block ends."""

    def __init__(self, base: Path, notebooks: list[Path], user: str | None = None,
                 extra: tuple[str, ...] = ()):
        self.base, self.user, self.port = base, user, None
        self.nb_dir = base / "notebooks"
        self.nb_dir.mkdir(parents=True)
        for nb in notebooks:
            shutil.copy(nb, self.nb_dir / nb.name)
        self.extra = extra

    def __enter__(self):
        from unildr_lab.viz.scene_viser import free_port

        b = self.base
        env = {**os.environ, "HOME": str(b / "home"), "JUPYTER_CONFIG_DIR": str(b / "cfg"),
               "JUPYTER_RUNTIME_DIR": str(b / "rt"), "JUPYTERLAB_WORKSPACES_DIR": str(b / "ws"),
               "JUPYTERLAB_SETTINGS_DIR": str(b / "settings"), "IPYTHONDIR": str(b / "ipy"),
               "JUPYTER_DATA_DIR": str(b / "data"), "MPLCONFIGDIR": str(b / "mpl")}
        (b / "home").mkdir()
        news = b / "settings" / "@jupyterlab" / "apputils-extension"     # no "official news?" popup
        news.mkdir(parents=True, exist_ok=True)
        (news / "notification.jupyterlab-settings").write_text('{"fetchNews": "false"}')
        self.port = free_port()
        args = " ".join([f"--port={self.port}", "--IdentityProvider.token=", "--ServerApp.password=",
                         "--LabApp.extension_manager=readonly",
                         "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate", *self.extra])
        # -o: take the environment as built (no pip install from a test)
        cmd = ["make", "--no-print-directory", "-o", ".venv/.env-stamp", "lab",
               f"LAB_DIR={self.nb_dir}", f"LAB_ARGS={args}"]
        if self.user:
            for p in [b, *b.rglob("*")]:
                os.chown(p, *_ids(self.user))
            cmd = ["runuser", "-u", self.user, "--", *cmd]
        self.log_path = b / "jupyter.log"
        self.log = open(self.log_path, "w")  # noqa: SIM115  (closed in __exit__)
        self.proc = subprocess.Popen(cmd, stdout=self.log, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
                                     start_new_session=True)
        try:
            _wait_for(f"{self.url}/api/status", self.proc)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __exit__(self, *exc):
        import signal

        try:
            os.killpg(self.proc.pid, signal.SIGTERM)    # make, its shell and jupyter: one group
        except ProcessLookupError:
            pass
        try:
            self.proc.wait(timeout=30)
            time.sleep(1.0)                             # jupyter's own shutdown after make's
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.log.close()

    def text(self) -> str:
        return self.log_path.read_text()[-3000:]


def _ids(user: str) -> tuple[int, int]:
    import pwd

    pw = pwd.getpwnam(user)
    return pw.pw_uid, pw.pw_gid


def test_make_lab_passes_allow_root_only_as_root():
    out = subprocess.run(["make", "-n", "--no-print-directory", "-o", ".venv/.env-stamp", "lab"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert "--ip=127.0.0.1" in out and "id -u" in out and "--allow-root" in out, out


def test_jupyterlab_shows_a_notebook(tmp_path):
    # a copy, so nothing JupyterLab writes (checkpoints, autosave) touches notebooks/
    with Lab(tmp_path, [ROOT / "notebooks" / "00_quickstart.ipynb"]) as lab:
        with urllib.request.urlopen(f"{lab.url}/api/contents/00_quickstart.ipynb", timeout=10) as r:
            assert r.status == 200
        img = screenshot(f"{lab.url}/lab/tree/00_quickstart.ipynb", tmp_path / "lab.png", size=(1200, 800),
                         budget_ms=15000)
    assert grey_variance(img) > MIN_VARIANCE
    assert grey_variance(img[100:300, 300:1150]) > MIN_VARIANCE, "the notebook panel is empty"
    # a kernel that shut down cleanly leaves no connection file behind
    assert not list((tmp_path / "rt").glob("kernel-*.json")), lab.text()


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("runuser") is None,
                    reason="needs root (to become another user) and runuser")
def test_make_lab_as_a_normal_user():
    """``make lab`` as an unprivileged user (no --allow-root): the server answers."""
    import tempfile

    python = str(ROOT / ".venv" / "bin" / "python")
    probe = subprocess.run(["runuser", "-u", "nobody", "--", python, "-c", "0"],
                           capture_output=True, text=True)
    if probe.returncode != 0:     # e.g. a venv whose interpreter lives under root's 0700 home
        pytest.skip(f"user nobody cannot run this .venv's python: {probe.stderr.strip()[-200:]}")

    base = Path(tempfile.mkdtemp(prefix="unildr-lab-user-"))     # not under root's 0700 pytest dir
    base.chmod(0o755)
    try:
        with Lab(base / "lab", [ROOT / "notebooks" / "00_quickstart.ipynb"], user="nobody") as lab:
            with urllib.request.urlopen(f"{lab.url}/api/contents/00_quickstart.ipynb", timeout=10) as r:
                assert r.status == 200
            cmdlines = " ".join(_cmdlines(lab.proc.pid))
            assert "--allow-root" not in cmdlines, "make lab passed --allow-root to a normal user"
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.skipif(os.geteuid() != 0 or shutil.which("runuser") is None,
                    reason="needs root (to become another user) and runuser")
def test_make_lab_command_line_as_a_normal_user():
    """What ``make lab`` runs as an unprivileged user, with a stand-in for jupyter that prints
    its arguments (works where that user cannot run the venv): 127.0.0.1, no --allow-root."""
    import tempfile

    base = Path(tempfile.mkdtemp(prefix="unildr-lab-args-"))
    try:
        base.chmod(0o755)
        fake = base / "jupyter"
        fake.write_text('#!/bin/sh\necho "ARGS: $*"\n')
        fake.chmod(0o755)
        res = subprocess.run(["runuser", "-u", "nobody", "--", "make", "--no-print-directory", "-o",
                              ".venv/.env-stamp", "lab", f"JUPYTER={fake}"],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        args = next((ln for ln in res.stdout.splitlines() if ln.startswith("ARGS:")), None)
        assert args is not None, res.stdout + res.stderr
        assert "--ip=127.0.0.1" in args and "--allow-root" not in args, args
        as_root = subprocess.run(["make", "--no-print-directory", "-o", ".venv/.env-stamp", "lab",
                                  f"JUPYTER={fake}"], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert "--allow-root" in as_root.stdout, as_root.stdout + as_root.stderr
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _cmdlines(pgid: int) -> list[str]:
    out = []
    for p in Path("/proc").glob("[0-9]*"):
        try:
            if os.getpgid(int(p.name)) == pgid:
                out.append((p / "cmdline").read_bytes().replace(b"\0", b" ").decode())
        except (OSError, ValueError):
            pass
    return out


# --- JupyterLab driven over the DevTools protocol: the viewers inside a running notebook -----------

VIEWER_NOTEBOOK = {
    "viser": [
        "import numpy as np\n"
        "from unildr_lab.tasks.tabletop import TabletopEnv, point_cloud\n"
        "from unildr_lab.viz.scene_viser import add_scene, frame, serving, show_inline\n"
        "scene = TabletopEnv().reset(1, 'relay')\n"
        "cloud = point_cloud(scene, 512)\n"
        "with serving() as server:\n"
        "    add_scene(server, scene, cloud)\n"
        "    frame(server, cloud)\n"
        "    show_inline(server, height=560)\n"],
    "rerun": [
        "from unildr_lab.tasks import get_task\n"
        "from unildr_lab.tasks.tabletop.expert import make_demos\n"
        "from unildr_lab.viz.rollout_rerun import rollout_to_rrd, show_rrd\n"
        "task = get_task('tabletop')\n"
        "demo = make_demos('stack', 1, 0, task.sim_config)[0]\n"
        "viewer = show_rrd(rollout_to_rrd(demo, 'demo.rrd'), height=560)\n"],
}


def _notebook(path: Path, cells: list[str]) -> Path:
    import json

    nb = {"cells": [{"cell_type": "code", "execution_count": None, "id": f"c{i}", "metadata": {},
                     "outputs": [], "source": src} for i, src in enumerate(cells)],
          "metadata": {"kernelspec": {"display_name": "Python 3", "language": "python", "name": "python3"}},
          "nbformat": 4, "nbformat_minor": 5}
    path.write_text(json.dumps(nb))
    return path


class DevTools:
    """Headless chromium with its DevTools protocol on a local port (websocket-client)."""

    def __init__(self, url: str, profile: Path, size=(1200, 800)):
        from unildr_lab.viz.scene_viser import free_port

        port = free_port()
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
             "--no-first-run", "--disable-extensions", "--mute-audio", "--hide-scrollbars",
             f"--remote-debugging-port={port}", "--remote-allow-origins=*", f"--user-data-dir={profile}",
             f"--window-size={size[0]},{size[1]}", url], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        import json

        import websocket

        end = time.monotonic() + 60
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2) as r:
                    pages = [t for t in json.loads(r.read()) if t.get("type") == "page"]
                if pages:
                    break
            except OSError:
                pass
            if time.monotonic() > end:
                raise TimeoutError("chromium's DevTools did not answer")
            time.sleep(0.3)
        self.ws = websocket.create_connection(pages[0]["webSocketDebuggerUrl"], timeout=60)
        self.n = 0

    def call(self, method: str, **params):
        import json

        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self.n:
                return msg.get("result", {})

    def js(self, expression: str):
        res = self.call("Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True)
        return res.get("result", {}).get("value")

    def wait(self, expression: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.js(expression):
                return True
            time.sleep(0.5)
        return False

    def png(self, path: Path) -> np.ndarray:
        import base64

        import matplotlib.image as mpimg

        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"]))
        return mpimg.imread(path)[..., :3]

    def close(self):
        try:
            self.ws.close()
        finally:
            self.proc.terminate()
            self.proc.wait(timeout=20)


KERNEL_IDLE = ("(() => { const w = window.jupyterapp && jupyterapp.shell.currentWidget;"
               " const s = w && w.sessionContext && w.sessionContext.session;"
               " const k = s && s.kernel; return !!k && k.status === 'idle'; })()")
RUN_ALL = "jupyterapp.commands.execute('notebook:run-all-cells').then(() => true)"
CELL_DONE = ("(() => { const w = jupyterapp.shell.currentWidget;"
             " return w.content.widgets.every(c => c.model.type !== 'code'"
             " || c.model.executionCount !== null)"
             " && w.sessionContext.session.kernel.status === 'idle'; })()")
ERRORS = ("document.querySelectorAll('.jp-OutputArea-output"
          "[data-mime-type=\"application/vnd.jupyter.stderr\"]').length")


def save_small_png(img: np.ndarray, path: Path, limit: int = 200_000) -> None:
    """``img`` as a palette PNG under ``limit`` bytes (halving the size until it fits)."""
    from PIL import Image

    im = Image.fromarray((np.clip(img, 0, 1) * 255).astype(np.uint8))
    while True:
        q = im.convert("P", palette=Image.Palette.ADAPTIVE, colors=64)
        q.save(path, optimize=True)
        if path.stat().st_size < limit or im.width < 300:
            return
        im = im.resize((im.width * 3 // 4, im.height * 3 // 4), Image.Resampling.LANCZOS)


@pytest.mark.parametrize("viewer", ["viser", "rerun"])
def test_viewer_inline_in_jupyterlab(tmp_path, viewer):
    """Run a notebook in JupyterLab (the browser executes its cells) and look at the viewer
    in the output: viser's framed scene in an iframe, or rerun's wasm viewer on a canvas."""
    nb = _notebook(tmp_path / f"{viewer}.ipynb", VIEWER_NOTEBOOK[viewer])
    with Lab(tmp_path / "lab", [nb], extra=("--LabApp.expose_app_in_browser=True",)) as lab:
        tools = DevTools(f"{lab.url}/lab/tree/{nb.name}", tmp_path / "profile")
        try:
            assert tools.wait(KERNEL_IDLE, 120), "the notebook's kernel did not start\n" + lab.text()
            assert tools.js(RUN_ALL)
            assert tools.wait(CELL_DONE, 180), "the cell did not finish\n" + lab.text()
            what = "iframe" if viewer == "viser" else ".jp-OutputArea-output canvas"
            assert tools.wait(f"document.querySelectorAll('{what}').length > 0", 90), f"no {what} in output"
            tools.js(f"jupyterapp.shell.collapseLeft(); "
                     f"document.querySelector('{what}').scrollIntoView({{block: 'center'}}); true")
            time.sleep(20 if viewer == "rerun" else 8)   # the viewer loads (rerun: ~65 MB of wasm), draws
            img = tools.png(tmp_path / f"{viewer}.png")
            errors = tools.js(ERRORS)
        finally:
            tools.close()
    assert not errors, f"{viewer}: the cell wrote to stderr"
    out = img[200:, 100:]                                   # below the toolbar, right of the sidebar
    assert grey_variance(out) > MIN_VARIANCE
    assert coloured_share(img) > 1e-3, f"{viewer}: nothing coloured in the view"
    if os.environ.get("UNILDR_SCREENSHOTS") == "1":
        target = ROOT / "docs" / "img" / f"jupyterlab-{viewer}.png"
        target.parent.mkdir(parents=True, exist_ok=True)
        save_small_png(img, target)
