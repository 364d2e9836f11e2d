"""The `enroll` command. Each subcommand is a dataclass: it parses, calls one library function and
renders the result. Every EnrollError becomes one line on stderr and exit status 1."""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Union

import numpy as np
import tyro
from rich.console import Console
from rich.logging import RichHandler
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from enroll.devices.select import RigOptions
from enroll.errors import EnrollError

DESCRIPTION = (
    "Teach a pose estimator a new object: calibrate the turntable, capture the object, align its "
    "sequences, synthesize training shards, and see what is enrolled. `enroll demo` runs it all on "
    "the simulated rig; add --backend mock to calibrate or capture to use it instead of hardware."
)

err = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)

_Flag = tyro.conf.FlagCreatePairsOff


def _asker(yes: bool, bar: Progress | None = None):
    """How a real rig's stage asks the person at the turntable (pausing the progress display)."""

    def ask(message: str) -> None:
        if yes:
            err.print(f"[dim]{message} (--yes: not waiting)[/dim]")
            return
        if not sys.stdin.isatty():
            raise EnrollError(
                f"{message} — but there is no terminal to answer; pass --yes for scripts"
            )
        if bar is not None:
            bar.stop()
        try:
            err.input(f"[bold]{message}[/bold] Press Enter when ready. ")
        finally:
            if bar is not None:
                bar.start()

    return ask


def _confirmer(yes: bool, bar: Progress | None = None):
    """Asks the user to agree to something that deletes data; with --yes or no terminal the
    answer is no (a script never deletes captures unasked)."""

    def confirm(question: str) -> bool:
        if yes or not sys.stdin.isatty():
            return False
        if bar is not None:
            bar.stop()
        try:
            answer = err.input(f"[bold]{question}.[/bold] Go ahead? [y/N] ")
        finally:
            if bar is not None:
                bar.start()
        return answer.strip().lower() in ("y", "yes")

    return confirm


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err,
        transient=False,
    )


@dataclass(frozen=True)
class Capture:
    """Capture an object: an empty-plate frame, then per sequence a resting pose and a full turn of the plate.

    Writes <root>/<object>/seq_NNN/ (see datasets/README.md). Each sequence appears only once all its
    views are on disk; --resume carries on after an interruption.
    """

    object: str
    """Name of the object (1-64 letters, digits, '_' or '-'); with --backend mock, a demo object
    (epsom_salts, hand_weight, reynolds_wrap, utility_brush, scissors, sticky_notes, mug) unless
    --model is given."""
    root: Path = Path("datasets")
    """Where enrolled objects live."""
    sequences: int = 3
    """Resting poses to capture."""
    views: int = 20
    """Stops of the plate per sequence, evenly spaced over one turn."""
    resume: Annotated[bool, _Flag] = False
    """Capture only the sequences that are not complete yet."""
    overwrite: Annotated[bool, _Flag] = False
    """Capture every sequence again, replacing complete ones."""
    yes: Annotated[bool, _Flag] = False
    """Do not wait at the placement prompts (for scripts)."""
    turn_timeout: float = 10.0
    """Seconds the plate may take for one turn step before it counts as stalled."""
    rig: Annotated[RigOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=RigOptions)

    def run(self) -> None:
        from enroll.capture.capture import CaptureConfig, SequenceResult
        from enroll.capture.session import run_capture

        config = CaptureConfig(
            object=self.object,
            root=self.root,
            sequences=self.sequences,
            views=self.views,
            resume=self.resume,
            overwrite=self.overwrite,
            turn_timeout_s=self.turn_timeout,
        )
        with _progress() as bar:

            class Shown:
                task = None

                def sequence_started(self, index: int, views: int) -> None:
                    self.task = bar.add_task(f"sequence {index}", total=views)

                def view_done(self, index: int, view: int, angle_rad: float) -> None:
                    bar.advance(self.task)

                def sequence_done(self, result: SequenceResult) -> None:
                    pass

            run = run_capture(
                self.rig, config, _asker(self.yes, bar), Shown(), _confirmer(self.yes, bar)
            )
        result = run.result
        for s in result.captured:
            out.print(f"[green]✓[/green] {s.path}  {s.views} views  {s.seconds:.1f} s")
        for c in run.clouds:
            out.print(f"[green]✓[/green] {c}")
        if not result.captured and not run.clouds:
            out.print(
                f"nothing to do: all {self.sequences} sequences of {self.object} are complete"
            )


@dataclass(frozen=True)
class Calibrate:
    """Calibrate the camera against the turntable with a ChArUco board lying on the plate.

    Without --board-image: turns the plate through its stops, detects the board in each view,
    fits the turntable axis and writes <root>/rig.json, which later captures use for every pose.
    With --board-image PATH: only writes the printable board and exits.
    """

    root: Path = Path("datasets")
    """Where rig.json is written."""
    board_image: Path | None = None
    """Write the board to print (PNG, ~300 dpi) to this path and stop."""
    angles: int = 16
    """Plate stops over one turn (at least 12 give a reliable axis)."""
    yes: Annotated[bool, _Flag] = False
    """Do not wait at the prompt to lay the board (for scripts)."""
    rig: Annotated[RigOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=RigOptions)

    def run(self) -> None:
        from enroll.calib import CalibConfig, write_board_image
        from enroll.calib.session import run_calibration

        config = CalibConfig(n_angles=self.angles)
        if self.board_image is not None:
            path = write_board_image(self.board_image, config.board)
            w, h = config.board.sheet_size_m
            out.print(
                f"[green]✓[/green] {path}: print it at {w * 100:.1f} x {h * 100:.1f} cm "
                f"(squares of {config.board.square_m * 1000:.0f} mm; measure one), lay it flat on the plate"
            )
            return
        with _progress() as bar:
            task = bar.add_task("calibrating", total=None)
            run = run_calibration(
                self.rig,
                self.root,
                _asker(self.yes, bar),
                config,
                lambda done, total: bar.update(task, completed=done, total=total),
            )
        c = run.calibration
        out.print(f"[green]✓[/green] {run.path}")
        out.print(
            f"  {c.n_views_used} views used, {c.n_views_skipped} skipped; reprojection RMS "
            f"{c.reprojection_rms_px:.2f} px; per-view rotation residual {c.axis_residuals.rot_max_deg:.2f} deg max; "
            f"encoder offset {np.rad2deg(c.encoder.offset_rad):.3f} deg, scale {c.encoder.scale:.5f}",
            soft_wrap=True,
        )
        for w in c.warnings:
            out.print(f"[yellow]warning:[/yellow] {w}", soft_wrap=True)


@dataclass(frozen=True)
class Clouds:
    """Fuse each complete sequence of an object into seq_NNN/cloud.ply (plate frame) and, once the
    object is aligned (alignment.json), its model cloud model.ply (object frame).

    enroll capture does this by itself on a calibrated rig; run it again after changing masks or
    the alignment.
    """

    object: str
    """Name of the object."""
    root: Path = Path("datasets")
    """Where enrolled objects live."""

    def run(self) -> None:
        from enroll.clouds import write_object_clouds
        from enroll.dataset import ObjectDir

        obj = ObjectDir(self.root, self.object)
        with _progress() as bar:
            task = bar.add_task("fusing", total=None)
            result = write_object_clouds(
                obj, progress=lambda done, total: bar.update(task, completed=done, total=total)
            )
        for p in result.sequences:
            out.print(f"[green]✓[/green] {p}")
        if result.model is not None:
            out.print(f"[green]✓[/green] {result.model}")
        else:
            out.print("no alignment.json yet: the model cloud comes after aligning the sequences")


@dataclass(frozen=True)
class Mesh:
    """Build the object's model: a closed, coloured triangle mesh (object frame, metres) fused
    from every aligned sequence, as <object>/mesh.ply and mesh.glb, with mesh.json saying how it
    was made and from which alignment. Run it again after the alignment changes (the mesh is then
    stale: enroll info says so, and export bop builds it anew)."""

    object: str
    """Name of the object."""
    root: Path = Path("datasets")
    """Where enrolled objects live."""

    def run(self) -> None:
        from enroll.dataset import ObjectDir
        from enroll.mesh import build_mesh

        obj = ObjectDir(self.root, self.object)
        with _progress() as bar:
            task = bar.add_task("mesh", total=None)

            def shown(step: str, done: int, total: int) -> None:
                bar.update(task, description=step, completed=done, total=total)

            rec = build_mesh(obj, progress=shown)
        closed = "[green]closed[/green]" if rec.closed else "[red]not closed[/red]"
        out.print(f"[green]✓[/green] {obj.path / 'mesh.ply'} (and mesh.glb, mesh.json)")
        out.print(
            f"{rec.faces} faces, {closed}, unseen {100 * rec.unseen_fraction:.1f} % of the surface, "
            f"fit to the cloud {rec.fit_mm['median']:.2f} mm median, {rec.seconds:.1f} s"
        )


@dataclass(frozen=True)
class Info:
    """Show what is enrolled under the root and what each object still lacks."""

    root: Path = Path("datasets")
    """Where enrolled objects live."""

    def run(self) -> None:
        from enroll.info import summarize

        s = summarize(self.root)
        if s.rig_calibrated:
            rig = "[green]calibrated[/green]"
        elif s.rig_problem:
            rig = f"[red]unusable[/red] ({s.rig_problem})"
        else:
            rig = "[yellow]not calibrated[/yellow] (enroll calibrate)"
        out.print(f"root {s.root}: rig {rig}", soft_wrap=True)
        if not s.objects:
            out.print(
                "no objects enrolled yet: enroll capture --object NAME (--backend mock to try)"
            )
            return
        t = Table(
            "object", "class", "sequences", "views", "calibrated", "clouds", "aligned", "mesh"
        )
        t.columns[0].no_wrap = True
        for o in s.objects:
            seqs = ", ".join(map(str, o.sequences)) or "-"
            if o.interrupted:
                seqs += f" (interrupted: {', '.join(map(str, o.interrupted))})"
            if o.damaged:
                seqs += f" (damaged: {', '.join(map(str, o.damaged))})"
            t.add_row(
                o.name,
                str(o.class_id),
                seqs,
                str(o.views),
                "yes" if o.calibrated else "no",
                str(o.clouds),
                "yes" if o.aligned else "no",
                o.mesh,
            )
        out.print(t)
        for o in s.objects:
            for step in o.missing:
                out.print(f"{o.name} needs {step}", soft_wrap=True)


@dataclass(frozen=True)
class BackgroundsRender:
    """Render simulated cluttered tote scenes (with exact label and instance maps) into
    <root>/backgrounds/, for enroll synthesize to paste objects onto."""

    root: Path = Path("datasets")
    """Where the backgrounds folder is."""
    n: int = 200
    """Scenes to add."""
    seed: int = 0
    """Seed of the scenes (the same seed gives the same scenes)."""
    width: int = 640
    """Image width in pixels (at least the pose crop)."""
    height: int = 480
    """Image height in pixels (at least the pose crop)."""

    def run(self) -> None:
        from enroll.synth.backgrounds import RenderConfig, render_backgrounds

        f = 615.0 * self.height / 480
        config = RenderConfig(width=self.width, height=self.height, fx=f)
        with _progress() as bar:
            task = bar.add_task("rendering", total=self.n)
            paths = render_backgrounds(
                self.root, self.n, self.seed, config, lambda d, t: bar.update(task, completed=d)
            )
        out.print(f"[green]✓[/green] {len(paths)} scenes in {self.root / 'backgrounds'}")


@dataclass(frozen=True)
class BackgroundsAdd:
    """Add your own scene photos (and their label maps) to <root>/backgrounds/."""

    images: tyro.conf.Positional[tuple[Path, ...]]
    """Colour images of the scenes (PNG or JPEG)."""
    root: Path = Path("datasets")
    """Where the backgrounds folder is."""
    labels: str | None = None
    """Glob of one-channel label maps (class per pixel), one per image in sorted order."""

    def run(self) -> None:
        from enroll.synth.backgrounds import add_backgrounds

        paths = add_backgrounds(self.root, self.images, self.labels)
        out.print(f"[green]✓[/green] {len(paths)} scenes added to {self.root / 'backgrounds'}")


@dataclass(frozen=True)
class Backgrounds:
    """Background scenes for synthesis: render simulated ones, or add your own."""

    action: Annotated[
        Union[
            Annotated[BackgroundsRender, tyro.conf.subcommand("render")],
            Annotated[BackgroundsAdd, tyro.conf.subcommand("add")],
        ],
        tyro.conf.OmitSubcommandPrefixes,
    ]

    def run(self) -> None:
        self.action.run()


@dataclass(frozen=True)
class Synthesize:
    """Compose pose training samples of aligned objects onto background scenes and write HDF5
    shards: <out>/<object>/{train,val}-NNNNN.h5 and manifest.json (see datasets/README.md)."""

    object: tuple[str, ...] = ()
    """Object(s) to synthesize (repeat or list several)."""
    all: Annotated[bool, _Flag] = False
    """Every enrolled object that is aligned."""
    root: Path = Path("datasets")
    """Where enrolled objects and backgrounds live."""
    out: Path | None = None
    """Where shard folders go (default <root>/shards)."""
    n: int = 3600
    """Pose samples per object: a multiple of its views (paper: 3 x 20 views x 60 rotations);
    0 for none."""
    scenes: int = 0
    """Segmentation scenes (several pasted objects, class and instance maps, every object's
    pose) over all the objects given, in <out>/<object>_scenes (one object) or <out>/scenes."""
    crop: int = 320
    """Side of the square pose crop, pixels."""
    jitter: float = 8.0
    """The crop centre moves up to this many pixels off the object origin."""
    max_occlusion: float = 0.5
    """At most this fraction of the object covered by occluders."""
    red_beta: float = 0.6
    """Strength of the focus encoding: pixels outside the object pushed this far towards red."""
    blend: str = "feather"
    """Pasted edges: none or feather."""
    split_by: str = "view"
    """view: whole source views go to validation (unseen views); sample: a random 80:20 split."""
    val_fraction: float = 0.2
    """Fraction of samples for validation."""
    shard_size: int = 1000
    """At most this many samples per shard file."""
    compression: str = "blosc-lz4"
    """blosc-lz4, blosc-zstd, gzip, none, or lzf (lzf output is not byte-identical between runs)."""
    seed: int = 0
    """The same seed and options give byte-identical shards."""
    workers: int = 0
    """Local processes (0: one per core)."""
    scheduler: str | None = None
    """Address of a Dask scheduler to run the shard tasks on instead (needs distributed)."""
    resume: Annotated[bool, _Flag] = False
    """Keep the shards an interrupted run finished (whose bytes are the ones its manifest
    recorded, or with no manifest that read back whole); write the rest."""
    overwrite: Annotated[bool, _Flag] = False
    """Replace existing shards."""

    def run(self) -> None:
        from enroll.synth.compositor import PoseConfig
        from enroll.synth.run import SampleCount, SynthConfig, aligned_objects, synthesize

        if self.all and self.object:
            raise EnrollError("give --object NAME or --all, not both")
        names = aligned_objects(self.root) if self.all else self.object
        if not names:
            raise EnrollError("no object given: --object NAME (or --all)")
        pose = PoseConfig(
            crop=self.crop,
            jitter_px=self.jitter,
            max_occlusion=self.max_occlusion,
            red_beta=self.red_beta,
            blend=self.blend,  # type: ignore[arg-type]  (checked in PoseConfig)
        )
        config = SynthConfig(
            objects=tuple(names),
            root=self.root,
            out=self.out,
            n=self.n,
            pose=pose,
            shard_size=self.shard_size,
            split_by=self.split_by,  # type: ignore[arg-type]  (checked in make_plan)
            val_fraction=self.val_fraction,
            seed=self.seed,
            compression=self.compression,
            workers=self.workers,
            resume=self.resume,
            overwrite=self.overwrite,
            scheduler=self.scheduler,
            command=" ".join(["enroll", *sys.argv[1:]]),
            scenes=self.scenes,
        )
        with _progress() as bar:

            class Shown:
                def __init__(self) -> None:
                    self.task = None
                    self.made = SampleCount()

                def started(self, name: str, samples: int, shards: int, skipped: int) -> None:
                    note = f" ({skipped} shards kept)" if skipped else ""
                    self.task = bar.add_task(f"{name}{note}", total=samples)

                def samples_done(self, name: str, shard: str, done: int) -> None:
                    bar.update(self.task, completed=self.made.update(name, shard, done))

                def shard_done(self, name: str, info) -> None:
                    self.samples_done(name, info.file, info.samples)

            results = synthesize(config, Shown())
        for r in results:
            what = "scenes" if r.kind == "seg" else "samples"
            out.print(
                f"[green]✓[/green] {r.path}  {r.train} train + {r.val} val {what} in "
                f"{len(r.shards)} shards ({r.written} written)"
            )


@dataclass(frozen=True)
class Verify:
    """Check a shard folder against its manifest: every shard present, sha256, schema."""

    folder: tyro.conf.Positional[Path]
    """A shard folder (<root>/shards/<name>)."""

    def run(self) -> None:
        from enroll.shards import verify

        rep = verify(self.folder)
        for p in rep.problems:
            err.print(f"[red]✗[/red] {p}", soft_wrap=True)
        if not rep.ok:
            raise EnrollError(
                f"{self.folder}: {len(rep.problems)} problem(s) in {rep.checked} shards; "
                "enroll synthesize --resume rewrites missing or altered shards, --overwrite all"
            )
        out.print(
            f"[green]✓[/green] {self.folder}: {rep.checked} shards, {rep.samples} samples verified"
        )


@dataclass(frozen=True)
class Align:
    """Align an object's sequences: a browser app (viser) with a 6D gizmo per sequence, automatic
    registration and symmetry detection; or, with --auto, all of it without a browser.

    Writes <root>/<object>/alignment.json (and model.ply on Save); autosaves each change to
    alignment.autosave.json, which reopening the app restores.
    """

    object: str
    """Name of the object."""
    root: Path = Path("datasets")
    """Where enrolled objects live."""
    auto: Annotated[bool, _Flag] = False
    """No browser: register, detect symmetry (unless --symmetry), save."""
    symmetry: str | None = None
    """With --auto: the symmetry in the object frame, e.g. "z:continuous,x:2" or "none"."""
    host: str = "127.0.0.1"
    """Address the app listens on: this machine only. Another (0.0.0.0: every interface) makes
    it reachable from the network, with a warning."""
    port: int = 8080
    """Port the app listens on (0: any free one; the link printed names it)."""

    def run(self) -> None:
        from enroll.dataset import ObjectDir

        obj = ObjectDir(self.root, self.object)
        if self.auto:
            from enroll.align.auto import LOOP_WARN_DEG, ambiguous, run_auto

            r = run_auto(obj, self.symmetry)
            t = Table("sequence", "fitness", "RMSE mm", "margin", "hypothesis")
            fits = r.state.snapshot.fits  # margins modulo the symmetry
            for name, reg in r.registrations.items():
                b = reg.best
                t.add_row(
                    name,
                    f"{b.fitness:.2f}",
                    f"{b.rmse_m * 1e3:.2f}",
                    f"{fits[name].margin:.3f}",
                    b.source,
                )
            out.print(t)
            for name in ambiguous(fits):
                out.print(
                    f"[yellow]![/yellow] {name}: the runner-up scores within "
                    f"{fits[name].margin:.3f} of the best; the shape and print hardly tell them "
                    f"apart. Check it in the browser (enroll align --object {self.object}) and "
                    "step through the close hypotheses."
                )
            for loop in r.loops:
                if loop.deg > LOOP_WARN_DEG:
                    then = (
                        "the poses now share that error out, so each may still be off by a "
                        "degree or two"
                        if loop.shared
                        else "too far apart to share out: one of them is a wrong answer"
                    )
                    out.print(
                        f"[yellow]![/yellow] {loop.a} and {loop.b} disagreed by {loop.deg:.1f}°: "
                        f"registered onto each other they did not land where their poses put "
                        f"them; {then}. Check them in the browser (enroll align --object "
                        f"{self.object}); an object a few cm across may need the camera nearer "
                        "(README)."
                    )
            out.print(f"symmetry: {r.state.snapshot.symmetry.describe()}")
            out.print(f"[green]✓[/green] {obj.path / 'alignment.json'}  ({r.seconds:.1f} s)")
            return
        if self.symmetry is not None:
            raise EnrollError("--symmetry goes with --auto (in the app, use the Symmetry panel)")
        from enroll.align.access import exposure_warning
        from enroll.align.app import AlignApp

        app = AlignApp(obj, self.host, self.port)
        try:
            url = app.start()
            warning = exposure_warning(app.address)
            if warning:
                err.print(f"[yellow]warning:[/yellow] {warning}", soft_wrap=True)
            # soft_wrap: the link (with its token) stays one line a terminal can open
            out.print(f"serving {self.object} at {url}  (Ctrl-C to stop)", soft_wrap=True)
            if app.restored:
                out.print(app.restored)
            import time

            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            out.print(
                "stopped; every change is in alignment.autosave.json, Save writes alignment.json"
            )
        finally:
            app.stop()


from enroll import cli_demo as _e2e  # noqa: E402  (demo, train, report, export)

Command = Union[
    Annotated[Calibrate, tyro.conf.subcommand("calibrate")],
    Annotated[Capture, tyro.conf.subcommand("capture")],
    Annotated[Clouds, tyro.conf.subcommand("clouds")],
    Annotated[Mesh, tyro.conf.subcommand("mesh")],
    Annotated[Info, tyro.conf.subcommand("info")],
    Annotated[Backgrounds, tyro.conf.subcommand("backgrounds")],
    Annotated[Synthesize, tyro.conf.subcommand("synthesize")],
    Annotated[Verify, tyro.conf.subcommand("verify")],
    Annotated[Align, tyro.conf.subcommand("align")],
    Annotated[_e2e.Demo, tyro.conf.subcommand("demo")],
    Annotated[_e2e.Train, tyro.conf.subcommand("train")],
    Annotated[_e2e.Report, tyro.conf.subcommand("report")],
    Annotated[_e2e.Export, tyro.conf.subcommand("export")],
]


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.WARNING,
        format="%(message)s",
        handlers=[RichHandler(console=err, show_path=False, show_time=False)],
    )
    try:
        # Option checks live in the configs' __post_init__, which tyro runs while parsing.
        cmd = tyro.cli(Command, args=argv, prog="enroll", description=DESCRIPTION)
        cmd.run()
    except EnrollError as e:
        err.print(f"[red]error:[/red] {e}", soft_wrap=True)
        return 1
    except KeyboardInterrupt:
        err.print(
            "[yellow]interrupted[/yellow]: nothing half-written is marked complete; --resume carries on"
        )
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
