"""The browser alignment app (`enroll align`): a viser server over one `AlignmentState`.

The reference sequence's cloud is fixed at the scene's origin (its plate frame); every other
sequence's cloud hangs under its own 6D transform gizmo and moves as it is dragged. An
object-frame gizmo sets the object's origin and axes. Buttons (named so for scripts and tests):
Auto-align, Refine (ICP), Next hypothesis, Undo, Save; a symmetry panel with Detect symmetry,
Apply symmetry and Preview symmetry. All tabs share the one state; each change is autosaved.
Auto-align does what `align --auto` does (`auto.align_all`: with no symmetry set yet it proposes
one and its frame), so both save the same margins and warn alike. The frame buttons and the
object gizmo move the symmetry with the frame (`AlignmentState.set_object_frame`).

Only the person who started it can connect (a session token in the link, the page's own origin:
`enroll.align.access`), and the app holds the object folder's writer lock while it runs, so a
second app or an `align --auto` on the same object is refused.
"""

from __future__ import annotations

import logging
import threading
import time
from contextlib import ExitStack

import numpy as np
import viser

from enroll.align.access import Address, Gate, check_address, new_token, viser_server
from enroll.align.auto import (
    LOOP_WARN_DEG,
    align_all,
    ambiguous,
    center_frame,
    fits_modulo,
    merged_model,
    prepare_all,
    principal_axes_frame,
    propose_symmetry,
    z_up_frame,
)
from enroll.align.registration import Prepared, Registration, RegistrationConfig, refine
from enroll.align.save import hold, save_alignment
from enroll.align.state import AlignmentState, SequenceFit, restore
from enroll.align.views import SequenceData, load_object
from enroll.dataset import ObjectDir
from enroll.errors import EnrollError, InvalidInputError
from enroll.geometry import R_from_quat, inv_T, make_T, quat_from_R
from enroll.symmetry import SymmetrySpec

log = logging.getLogger(__name__)

GIZMO_SCALE = 0.12  # metres: a sequence gizmo's arrow length
SHOW_POINTS = 40000  # per sequence: what the browser draws (registration uses its own grids)
_COLOURS = [(230, 80, 60), (60, 160, 230), (90, 200, 90), (220, 180, 40), (180, 90, 220)]


def _pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a (4, 4) transform, as viser wants them."""
    return quat_from_R(T[:3, :3]), T[:3, 3].copy()


def _matrix(wxyz: np.ndarray, position: np.ndarray) -> np.ndarray:
    return make_T(R_from_quat(wxyz), np.asarray(position, np.float64))


def _on_release(cb):
    """A transform-controls `on_update` callback that calls cb(event) once a drag ends (viser
    reports every drag phase there; the cloud follows the gizmo in the browser meanwhile)."""

    def on_update(event) -> None:
        if event.phase == "end":
            cb(event)

    return on_update


class AlignApp:
    """One object's alignment served on host:port (port 0: any free port; `port` is then the one
    bound). `start()` returns the link once serving; `stop()`.

    Takes the object folder's writer lock on construction (BusyError naming the holder) and
    keeps it until `stop()`. token: what a client must present (default: a new random one)."""

    def __init__(
        self,
        obj: ObjectDir,
        host: str = "127.0.0.1",
        port: int = 8080,
        config: RegistrationConfig = RegistrationConfig(),
        token: str | None = None,
    ) -> None:
        self.obj = obj
        self.host, self.port = host, port
        self.config = config
        self.token = token if token is not None else new_token()
        self.address: Address = check_address(host, port)  # before the slow part
        self._held = ExitStack()
        self._held.enter_context(hold(obj, "enroll align"))
        try:
            self.data: list[SequenceData] = load_object(obj)
            self.by_name = {d.name: d for d in self.data}
            self.state = AlignmentState([d.name for d in self.data], self.data[0].name, obj.path)
            self.restored = restore(self.state)
        except BaseException:
            self._held.close()
            raise
        self._prepared: dict[str, Prepared] = {}
        self._regs: dict[str, Registration] = {}
        self._alt_index: dict[str, int] = {}
        self._busy = threading.Lock()
        self._syncing = False
        self.server: viser.ViserServer | None = None

    # ---------------------------------------------------------------- lifecycle

    def start(self) -> str:
        try:
            self.server = viser_server(
                Gate(self.token, self.address.loopback), self.host, self.port
            )
        except BaseException:
            self.stop()
            raise
        bound = self.server.get_port()
        if self.port not in (0, bound):  # taken since the check: viser moved to the next one
            self.stop()
            raise EnrollError(f"port {self.port} on {self.host} is in use: pass another --port")
        self.port = bound
        # the scene is a turntable object, tens of centimetres across: start close to it
        top = float(np.percentile(self.data[0].points[:, 2], 95))
        self.server.initial_camera.position = (0.35, -0.35, 0.25 + top)
        self.server.initial_camera.look_at = (0.0, 0.0, 0.5 * top)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self._build_scene()
        self._build_gui()
        self._sync()
        if self.restored:
            self._say(self.restored)
        return self.url

    @property
    def url(self) -> str:
        """The link to open, token included (a wildcard host: this machine's loopback)."""
        host = self.host if self.host not in ("0.0.0.0", "::") else "127.0.0.1"
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/?token={self.token}"

    def stop(self) -> None:
        """Stop serving and release the object folder."""
        try:
            if self.server is not None:
                self.server.stop()
                self.server = None
        finally:
            self._held.close()

    def prepared(self) -> dict[str, Prepared]:
        missing = [d for d in self.data if d.name not in self._prepared]
        if missing:
            self._prepared.update(prepare_all(missing, self.config))
        return self._prepared

    # ---------------------------------------------------------------- scene

    def _cloud_arrays(self, d: SequenceData, k: int) -> tuple[np.ndarray, np.ndarray]:
        p, c = d.points, d.colors
        if len(p) > SHOW_POINTS:
            pick = np.random.default_rng(k).choice(len(p), SHOW_POINTS, replace=False)
            p, c = p[pick], c[pick]
        rgb = (np.clip(c, 0, 1) * 255).astype(np.uint8)
        # a tint per sequence so the person can tell them apart
        tint = np.array(_COLOURS[k % len(_COLOURS)], np.float32)
        rgb = (0.75 * rgb + 0.25 * tint).astype(np.uint8)
        return p.astype(np.float32), rgb

    def _build_scene(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+z")
        self.controls: dict[str, viser.TransformControlsHandle] = {}
        self.pivot: dict[str, np.ndarray] = {}  # the gizmo in the sequence's plate frame
        for k, d in enumerate(self.data):
            p, rgb = self._cloud_arrays(d, k)
            if d.name == self.state.reference:
                # float32: viser's default float16 costs millimetres away from the origin
                sc.add_point_cloud(f"/{d.name}", p, rgb, point_size=0.002, precision="float32")
                continue
            ctl = sc.add_transform_controls(f"/{d.name}", scale=GIZMO_SCALE, depth_test=False)
            # the gizmo sits over the cloud's top centre (it turns the cloud about that point,
            # and its handles come before the cloud's points under the pointer)
            top = d.points.mean(0)
            top[2] = float(d.points[:, 2].max()) + 0.01
            self.pivot[d.name] = make_T(np.eye(3), top)
            sc.add_point_cloud(
                f"/{d.name}/cloud",
                p,
                rgb,
                point_size=0.002,
                precision="float32",
                position=tuple(-top),
            )
            ctl.on_update(_on_release(self._dragged(d.name)))
            self.controls[d.name] = ctl
        self.obj_ctl = sc.add_transform_controls("/object", scale=0.08, depth_test=False)
        sc.add_frame("/object/axes", axes_length=0.05, axes_radius=0.0015)
        self.obj_ctl.on_update(_on_release(lambda _e: self._guard(self._object_dragged)))
        self.preview: list = []

    def _dragged(self, name: str):
        def cb(_event) -> None:
            ctl = self.controls[name]
            T_ref_gizmo = _matrix(ctl.wxyz, ctl.position)
            self._guard(lambda: self.state.set_pose(name, T_ref_gizmo @ inv_T(self.pivot[name])))
            self._status()

        return cb

    def _object_dragged(self) -> None:
        self._move_frame(_matrix(self.obj_ctl.wxyz, self.obj_ctl.position), "object frame moved")

    def _move_frame(self, T_ref_obj: np.ndarray, what: str) -> None:
        """A frame button or the object gizmo: the frame moves, the symmetry with it."""
        before = self.state.snapshot.symmetry
        T = self.state.set_object_frame(T_ref_obj)
        self._sync()
        text = what
        if not before.is_none:
            text += f"; symmetry now {self.state.snapshot.symmetry.describe()} in the new frame"
        if np.linalg.norm(T[:3, 3] - T_ref_obj[:3, 3]) > 1e-6:
            text += " (the origin kept on its axes)"
        self._say(text)

    def _sync(self) -> None:
        """Put every gizmo where the state says (after undo, registration, restore)."""
        s = self.state.snapshot
        for name, ctl in self.controls.items():
            ctl.wxyz, ctl.position = _pose(s.T_ref[name] @ self.pivot[name])
        self.obj_ctl.wxyz, self.obj_ctl.position = _pose(s.T_ref_obj)
        self.sym_text.value = s.symmetry.describe()
        self._status()

    # ---------------------------------------------------------------- GUI

    def _build_gui(self) -> None:
        g = self.server.gui
        g.add_markdown(f"**{self.obj.name}**: reference {self.state.reference} (fixed)")
        others = [d.name for d in self.data if d.name != self.state.reference]
        self.selected = g.add_dropdown("Sequence", others, initial_value=others[0])
        self.btn_auto = g.add_button("Auto-align")
        self.btn_refine = g.add_button("Refine (ICP)")
        self.btn_next = g.add_button("Next hypothesis")
        self.btn_undo = g.add_button("Undo")
        self.btn_save = g.add_button("Save")
        self.status = g.add_markdown("")
        self.message = g.add_markdown("")
        with g.add_folder("Object frame"):
            b_center = g.add_button("Origin at centre")
            b_axes = g.add_button("Principal axes")
            b_up = g.add_button("Z up")
        with g.add_folder("Symmetry"):
            self.sym_text = g.add_text("Symmetry", "none", hint="e.g. z:continuous,x:2 or none")
            b_detect = g.add_button("Detect symmetry")
            b_apply = g.add_button("Apply symmetry")
            b_preview = g.add_button("Preview symmetry")
            self.sym_report = g.add_markdown("")
        self.btn_auto.on_click(lambda _e: self._run(self._auto))
        self.btn_refine.on_click(lambda _e: self._run(self._refine))
        self.btn_next.on_click(lambda _e: self._guard(self._next))
        self.btn_undo.on_click(lambda _e: self._guard(self._undo))
        self.btn_save.on_click(lambda _e: self._run(self._save))
        b_center.on_click(lambda _e: self._guard(self._center))
        b_axes.on_click(lambda _e: self._guard(self._axes))
        b_up.on_click(lambda _e: self._guard(self._z_up))
        b_detect.on_click(lambda _e: self._run(self._detect))
        b_apply.on_click(lambda _e: self._guard(self._apply_symmetry))
        b_preview.on_click(lambda _e: self._guard(self._preview))

    def _say(self, text: str) -> None:
        self.message.content = text
        log.info("%s", text)

    def _status(self) -> None:
        s = self.state.snapshot
        rows = ["| sequence | fitness | RMSE mm | margin |", "|---|---|---|---|"]
        for n in self.state.names:
            if n == self.state.reference:
                rows.append(f"| {n} | reference | | |")
                continue
            f = s.fits.get(n, SequenceFit())
            fmt = lambda v, k=1.0, d=2: "-" if v is None else f"{v * k:.{d}f}"  # noqa: E731
            rows.append(
                f"| {n} | {fmt(f.fitness)} | {fmt(f.rmse_m, 1e3)} | {fmt(f.margin, 1, 3)} |"
            )
        self.status.content = "\n".join(rows)

    def _guard(self, fn) -> None:
        try:
            fn()
        except EnrollError as e:
            self._say(f"**error:** {e}")

    def _run(self, fn) -> None:
        """Long actions one at a time (a second click while one runs is refused)."""
        if not self._busy.acquire(blocking=False):
            self._say("busy: wait for the running action to finish")
            return
        try:
            self._guard(fn)
        finally:
            self._busy.release()

    # ---------------------------------------------------------------- actions

    def _auto(self) -> None:
        self._say("auto-aligning…")
        t = time.perf_counter()
        try:
            # what `align --auto` does (one Undo takes it all back): the same margins
            done = align_all(self.data, self.state, self.prepared(), self.config)
        except Exception as e:  # a failed registration leaves the person's poses as they were
            log.exception("auto-align failed")
            raise EnrollError(f"auto-align failed ({e}); the poses are unchanged") from e
        regs = done.registrations
        self._regs.update(regs)
        self._alt_index = {n: 0 for n in regs}
        self._sync()
        fits = {n: self.state.snapshot.fits[n] for n in regs}
        worst = min(f.margin for f in fits.values() if f.margin is not None)
        text = f"auto-aligned in {time.perf_counter() - t:.1f} s; smallest margin {worst:.3f}"
        if done.detection is not None:
            text += f"; symmetry {self.state.snapshot.symmetry.describe()} (proposed)"
        text += self._ambiguity(fits)
        for loop in done.loops:
            if loop.deg > LOOP_WARN_DEG:
                text += f"; {loop.a} and {loop.b} disagreed by {loop.deg:.1f}°"
                text += " (shared out: check both)" if loop.shared else " (one is wrong)"
        self._say(text)

    def _refine(self) -> None:
        name = self.selected.value
        P = self.prepared()
        t = time.perf_counter()
        try:
            h = refine(P[name], P[self.state.reference], self.state.T_ref(name), self.config)
        except Exception as e:
            log.exception("refine failed")
            raise EnrollError(f"refine failed ({e}); {name} is unchanged") from e
        if not np.all(np.isfinite(h.T_b_a)) or h.fitness <= 0:
            raise EnrollError(f"ICP found no overlap for {name}: move it closer first; unchanged")
        self.state.set_pose(name, h.T_b_a, SequenceFit(h.fitness, h.rmse_m, None))
        self._sync()
        self._say(f"refined {name} in {(time.perf_counter() - t) * 1e3:.0f} ms")

    def _next(self) -> None:
        name = self.selected.value
        r = self._regs.get(name)
        if r is None or len(r.alternatives) < 2:
            raise EnrollError(f"no other hypotheses for {name}: run Auto-align first")
        i = (self._alt_index.get(name, 0) + 1) % min(len(r.alternatives), 5)
        self._alt_index[name] = i
        h = r.alternatives[i]
        (fit,) = fits_modulo({name: r}, self.state, chosen={name: i}).values()
        self.state.set_pose(name, h.T_b_a, fit)
        self._sync()
        self._say(
            f"{name}: hypothesis {i + 1} ({h.source}), score {h.score:.3f} vs best {r.best.score:.3f}"
        )

    def _undo(self) -> None:
        if not self.state.undo():
            raise EnrollError("nothing to undo")
        self._sync()
        self._say("undone")

    def _save(self) -> None:
        path, model = save_alignment(self.obj, self.state)
        self._say(f"saved {path.name} and {model.name}")

    @staticmethod
    def _ambiguity(fits: dict[str, SequenceFit]) -> str:
        """The warning `align --auto` gives (`ambiguous` over the same margins), or ""."""
        close = ambiguous(fits)
        if not close:
            return ""
        return f" (ambiguous: {', '.join(close)}; step through the close hypotheses)"

    def _refits(self, spec: SymmetrySpec, T_ref_obj: np.ndarray) -> dict[str, SequenceFit]:
        """The margins modulo a new symmetry (in frame T_ref_obj) of the sequences whose fit is
        still the hypothesis Auto-align or Next hypothesis left them at (not since refined)."""
        now = self.state.snapshot.fits
        chosen = {n: self._alt_index.get(n, 0) for n in self._regs}
        regs = {
            n: r
            for n, r in self._regs.items()
            if (now[n].fitness, now[n].rmse_m)
            == (r.alternatives[chosen[n]].fitness, r.alternatives[chosen[n]].rmse_m)
        }
        return fits_modulo(regs, self.state, spec, T_ref_obj, chosen)

    def _center(self) -> None:
        T = self.state.snapshot.T_ref_obj
        self._move_frame(center_frame(self.data, self.state, T[:3, :3]), "origin at the centre")

    def _axes(self) -> None:
        self._move_frame(principal_axes_frame(self.data, self.state), "principal axes")

    def _z_up(self) -> None:
        self._move_frame(z_up_frame(self.state.snapshot.T_ref_obj), "z up")

    def _detect(self) -> None:
        det = propose_symmetry(self.data, self.state, self._prepared)
        fits = self._refits(det.spec, det.T_points_obj)
        self.state.set_frame_and_symmetry(det.T_points_obj, det.spec, fits)
        lines = [f"proposed: **{det.spec.describe()}** (object frame set to its axes)", ""]
        lines += ["| axis | kind | residual mm | |", "|---|---|---|---|"]
        for c in det.candidates:
            ax = " ".join(f"{v:.2f}" for v in c.axis)
            lines.append(
                f"| {ax} | {c.kind} | {c.residual_m * 1e3:.2f} | {'yes' if c.passed else ''} |"
            )
        self.sym_report.content = "\n".join(lines)
        self._sync()
        self._say(f"symmetry: {det.spec.describe()} (detected)" + self._ambiguity(fits))

    def _apply_symmetry(self) -> None:
        try:
            spec = SymmetrySpec.parse(self.sym_text.value)
        except InvalidInputError as e:
            raise EnrollError(str(e)) from e
        fits = self._refits(spec, self.state.snapshot.T_ref_obj)
        self.state.set_symmetry(spec, fits)
        self._sync()
        self._say(f"symmetry: {spec.describe()}" + self._ambiguity(fits))

    def _preview(self) -> None:
        for h in self.preview:
            h.remove()
        self.preview = []
        s = self.state.snapshot
        m = merged_model(self.data, self.state, 0.004)
        T_obj_ref = np.linalg.inv(s.T_ref_obj)
        p_obj = np.asarray(m.points) @ T_obj_ref[:3, :3].T + T_obj_ref[:3, 3]
        for k, G in enumerate(s.symmetry.elements(4)[1:9]):
            q = p_obj @ G.T
            q = q @ s.T_ref_obj[:3, :3].T + s.T_ref_obj[:3, 3]
            self.preview.append(
                self.server.scene.add_point_cloud(
                    f"/preview/{k}",
                    q.astype(np.float32),
                    np.array(_COLOURS[k % len(_COLOURS)], np.uint8),
                    point_size=0.0015,
                    precision="float32",
                )
            )
        self._say(f"preview: the model under {len(self.preview)} symmetry elements (colours)")


__all__ = ["AlignApp"]
