"""The MI Browser: rover -> sol -> stack pages over a product store, read-only.

``create_app(store_root)`` returns the FastAPI app that ``mitk browse`` serves. Pages are
rendered on the server from the catalog (`store.catalog`) and the files the publish step wrote
(``previews/previews.json``, ``manifest.json``); the stack page's little script preloads every
frame and flips between them.

Safety: only GET routes; files are served only from inside a stack folder of the store (paths
are checked component by component and after resolving symlinks); previews are looked up by
name in ``previews.json``, never by a path from the URL.
"""

from __future__ import annotations

import json
import mimetypes
import threading
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
from fastapi import FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi.templating import Jinja2Templates
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from mitk_ops.errors import BadInputError
from schemas.store import STEPS, Manifest, PreviewIndex, StackSummary
from store.catalog import Catalog
from store.layout import (
    QUARANTINE_DIR,
    ROVERS,
    StackPaths,
    held_images,
    parse_sol_dirname,
    sol_dirname,
    validate_stack_id,
)
from store.previews import PREVIEWS_JSON
from store.versions import list_versions, version_dir

__all__ = ["create_app", "resolve_store_file"]

HERE = Path(__file__).resolve().parent
# The four views the issue names, in display order: (preview prefix, title).
FRAME_VIEWS = (
    ("original", "Original"),
    ("registered", "Registered"),
    ("parallax", "Parallax removed"),
)
MAP_VIEWS = (
    ("parallax_magnitude", "Parallax magnitude"),
    ("depth_index", "Winning image (depth from focus)"),
    ("depth_mm", "Depth (mm)"),
    ("shadow_mask", "Shadow mask"),
)
_IMMUTABLE = "public, max-age=31536000, immutable"

# Content security: everything from this server, nothing inline that executes.
_SECURITY_HEADERS = {
    "Content-Security-Policy": (
        # blob: for the 3-D viewer: three.js decodes a GLB's embedded texture from a blob URL
        "default-src 'self'; img-src 'self' data: blob:; connect-src 'self' blob:; "
        "script-src 'self'; style-src 'self'; "
        "object-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
    ),
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}

mimetypes.add_type("image/tiff", ".tif")
mimetypes.add_type("application/json", ".json")


def resolve_store_file(store_root: Path, relpath: str) -> Path | None:
    """Map a URL path to a file inside a stack folder of the store, or None.

    Parameters
    ----------
    store_root : Path
        The store root, already resolved.
    relpath : str
        ``<rover>/sol<NNNN>/<stack_id>/<path inside the stack>`` with ``/`` separators, or
        ``quarantine/<file>`` (the copies of quarantined files, linked from their page).

    Returns
    -------
    Path or None
        The resolved file; None for anything else: empty, absolute, ``.``/``..`` or hidden
        components, backslashes or NUL, a path outside a stack folder (e.g. the catalog), a
        missing file, or a symlink whose target is outside the store.
    """
    if not relpath or "\x00" in relpath or "\\" in relpath or relpath.startswith("/"):
        return None
    parts = relpath.split("/")
    # '' (a '//' or trailing '/'), '.', '..' and hidden names (lock and temp files) are refused.
    if any(part in ("", ".", "..") or part.startswith(".") for part in parts):
        return None
    quarantined = len(parts) == 2 and parts[0] == QUARANTINE_DIR
    if not quarantined:
        if len(parts) < 4 or parts[0] not in ROVERS or parse_sol_dirname(parts[1]) is None:
            return None
        try:
            validate_stack_id(parts[2])
        except BadInputError:
            return None
    try:
        resolved = store_root.joinpath(*parts).resolve(strict=True)
    except (OSError, RuntimeError):  # missing, or a symlink loop
        return None
    if not resolved.is_relative_to(store_root) or not resolved.is_file():
        return None
    return resolved


@dataclass
class _Cached:
    stamp: tuple[int, int]
    value: Any


class _JsonFileCache:
    """Parsed JSON records (previews.json, manifest.json) kept until the file changes.

    A sol page shows dozens of stacks; re-parsing each one's previews.json per request would
    be most of the render time. The key is (mtime_ns, size): atomic replacement changes both.
    """

    def __init__(self, max_entries: int = 4096):
        self._entries: dict[Path, _Cached] = {}
        self._lock = threading.Lock()
        self._max = max_entries

    def load(self, path: Path, model: type[BaseModel]) -> Any | None:
        try:
            st = path.stat()
        except OSError:
            return None
        stamp = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._entries.get(path)
        if hit is not None and hit.stamp == stamp:
            return hit.value
        try:
            value = model.model_validate_json(path.read_bytes())
        except (OSError, ValueError):
            return None  # half-published or foreign file: treat as absent
        with self._lock:
            if len(self._entries) >= self._max:
                self._entries.clear()
            self._entries[path] = _Cached(stamp, value)
        return value


class _StudyRate(BaseModel):
    codec: str
    target_bits_per_pixel: float
    bits_per_pixel: float
    registration_diff_px: float
    map_epe_diff_px: float
    merge_psnr_db: float
    high_frequency_loss: float
    within_tolerances: bool


class _StudyDocument(BaseModel):
    """What the plan page reads of ``plan/compression.json`` (`tasks.plan`)."""

    rates: list[_StudyRate]
    jpeg: list[_StudyRate] = []
    recommended_bits_per_pixel: float | None = None
    borderline: bool = False
    max_registration_diff_px: float
    min_psnr_db: float


class _PlanCache:
    """`plan_stack` advice per depth map, kept until the file changes (the Monte Carlo takes
    a good fraction of a second)."""

    def __init__(self, max_entries: int = 256):
        self._entries: dict[Path, _Cached] = {}
        self._lock = threading.Lock()
        self._max = max_entries

    def of(self, depth_path: Path):
        import tifffile

        from mitk_ops.planning import plan_stack, relief_from_depth_map

        st = depth_path.stat()
        stamp = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._entries.get(depth_path)
        if hit is not None and hit.stamp == stamp:
            return hit.value
        plan = plan_stack(relief_from_depth_map(tifffile.imread(depth_path)))
        with self._lock:
            if len(self._entries) >= self._max:
                self._entries.clear()
            self._entries[depth_path] = _Cached(stamp, plan)
        return plan


def _taken_step_mm(paths: StackPaths) -> float | None:
    """Mean camera step of the stack along its axis, from its ``stack.json`` (None if unknown)."""
    import json

    try:
        record = json.loads((paths.dir / "stack.json").read_text())
    except (OSError, ValueError):
        return None
    axis = record.get("axis_distance_mm") if isinstance(record, dict) else None
    if not isinstance(axis, list) or len(axis) < 2:
        return None
    return float(abs(axis[-1] - axis[0]) / (len(axis) - 1))


def _parse_sol(text: str) -> int:
    # Sols are plain non-negative integers in URLs; anything else is an unknown sol (404).
    if not text.isascii() or not text.isdigit() or len(text) > 7:
        raise HTTPException(404, f"unknown sol {text!r}")
    return int(text)


#: A step running longer than this has lost its run (no step of one stack takes minutes).
STALLED_AFTER = timedelta(minutes=30)


def status_note(stack: StackSummary, now: datetime | None = None) -> str | None:
    """A line on a stack's status for the browser: what is running (or seems stalled: its
    run was probably killed), what a pending stack has done; None when there is nothing."""
    if stack.status == "running":
        record = stack.steps.get(stack.running_step or "")
        now = now or datetime.now(UTC)
        if record is not None and now - record.updated_at > STALLED_AFTER:
            started = record.updated_at.astimezone(UTC).strftime("%Y-%m-%d %H:%M UTC")
            return (f"stalled: step {stack.running_step} started {started} and never "
                    "finished; its run was probably killed. Rerun it (mitk reprocess "
                    f"{stack.stack_id}, or Retry in the Prefect dashboard)")
        return f"processing: step {stack.running_step} is running"
    if stack.status == "pending":
        done = [s for s, rec in stack.steps.items() if rec.status == "done"]
        return "waiting to be processed" + (f" (done: {', '.join(done)})" if done else "")
    if stack.status == "stale":
        stale = [s for s, rec in stack.steps.items() if rec.status == "stale"]
        return f"stale: {', '.join(stale)} made by an older algorithm version; reprocessing due"
    return None


def _registration_quality(path: Path) -> list[dict[str, Any]]:
    """Per image of ``registration.json``: confidence, whether it was used, and why not."""
    try:
        document = json.loads(path.read_text())
    except (OSError, ValueError):
        return []
    rows = []
    for i, entry in enumerate(document.get("images", [])):
        rows.append(
            {
                "index": i,
                "name": Path(str(entry.get("path", ""))).name,
                "confidence": entry.get("confidence"),
                "trusted": entry.get("trusted", True),
                "flags": "; ".join([*entry.get("flags", []),
                                    *filter(None, [entry.get("shadow_caution")])]),
            }
        )
    return rows


def create_app(store_root: str | Path, *, catalog: Catalog | None = None) -> FastAPI:
    """Build the browser app over a product store.

    Parameters
    ----------
    store_root : str or Path
        The store folder (``mitk browse --store``).
    catalog : Catalog, optional
        The catalog to read; by default the store's (``MITK_CATALOG_URL`` or
        ``<store>/catalog.sqlite``), opened without creating anything.

    Returns
    -------
    FastAPI

    Raises
    ------
    BadInputError
        If the store folder or its catalog does not exist.
    """
    root = Path(store_root).resolve()
    if not root.is_dir():
        raise BadInputError("store folder not found", store_root)
    cat = catalog if catalog is not None else Catalog(root, create=False)
    templates = Jinja2Templates(directory=str(HERE / "templates"))
    templates.env.globals.update(sol_dirname=sol_dirname, steps=STEPS)
    records = _JsonFileCache()
    plans = _PlanCache()

    # No OpenAPI/Swagger pages: they load their assets from a CDN, and these machines are offline.
    app = FastAPI(title="MI Browser", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.store_root = root
    app.state.catalog = cat
    app.mount("/static", StaticFiles(directory=str(HERE / "static")), name="static")

    @app.middleware("http")
    async def security_headers(request: Request, call_next):
        response = await call_next(request)
        for name, value in _SECURITY_HEADERS.items():
            response.headers.setdefault(name, value)
        return response

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        if exc.status_code == 404 and "text/html" in request.headers.get("accept", ""):
            return templates.TemplateResponse(
                request, "404.html", {"message": exc.detail}, status_code=404
            )
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)

    # -- lookups shared by the routes ---------------------------------------------------
    def known_rover(rover: str) -> str:
        if rover not in ROVERS or rover not in cat.rovers():
            raise HTTPException(404, f"unknown rover {rover!r}")
        return rover

    def known_stack(rover: str, sol: int, stack_id: str) -> tuple[StackSummary, StackPaths]:
        stack = cat.stack(stack_id) if rover in ROVERS else None
        if stack is None or stack.rover != rover or stack.sol != sol:
            raise HTTPException(404, f"unknown stack {stack_id!r} in {rover} sol {sol}")
        return stack, StackPaths(root, rover, sol, stack_id)

    def previews_of(paths: StackPaths) -> PreviewIndex | None:
        return records.load(paths.previews / PREVIEWS_JSON, PreviewIndex)

    def manifest_of(paths: StackPaths) -> Manifest | None:
        return records.load(paths.manifest, Manifest)

    def preview_url(paths: StackPaths, index: PreviewIndex, name: str) -> str:
        # The content hash in the URL makes the response cacheable for ever (see preview()).
        sha = index.files[name].sha256[:16]
        return f"/previews/{paths.rover}/{paths.sol}/{paths.stack_id}/{name}.png?v={sha}"

    # -- pages --------------------------------------------------------------------------
    @app.get("/", response_class=HTMLResponse)
    def rovers_page(request: Request):
        rovers = []
        for rover in cat.rovers():
            sols = cat.sols(rover)
            counts = {s: sum(1 for x in sols if x.status == s) for s in ("done", "failed", "stale")}
            rovers.append({"name": rover, "n_sols": len(sols), "counts": counts})
        context = {"rovers": rovers, "n_quarantined": len(_quarantine_notes(root))}
        return templates.TemplateResponse(request, "index.html", context)

    @app.get("/quarantine", response_class=HTMLResponse)
    def quarantine_page(request: Request):
        context = {"notes": _quarantine_notes(root)}
        return templates.TemplateResponse(request, "quarantine.html", context)

    @app.get("/rovers/{rover}", response_class=HTMLResponse)
    def sols_page(request: Request, rover: str):
        known_rover(rover)
        context = {"rover": rover, "sols": cat.sols(rover)}
        return templates.TemplateResponse(request, "rover.html", context)

    @app.get("/rovers/{rover}/sols/{sol}", response_class=HTMLResponse)
    def stacks_page(request: Request, rover: str, sol: str):
        known_rover(rover)
        sol_n = _parse_sol(sol)
        summary = cat.sol(rover, sol_n)
        if summary is None:
            raise HTTPException(404, f"unknown sol {sol_n} of {rover}")
        cards = []
        for stack in cat.stacks(rover, sol_n):
            paths = StackPaths(root, rover, sol_n, stack.stack_id)
            index = previews_of(paths)
            thumb = None
            if index is not None:
                name = "thumbnail" if "thumbnail" in index.files else "merged"
                thumb = preview_url(paths, index, name) if name in index.files else None
            cards.append({"stack": stack, "thumbnail": thumb})
        held = [p.name for p in held_images(root, rover, sol_n)]
        context = {"rover": rover, "sol": summary, "cards": cards, "held": held,
                   "n_quarantined": len(_quarantine_notes(root))}
        return templates.TemplateResponse(request, "sol.html", context)

    @app.get("/rovers/{rover}/sols/{sol}/stacks/{stack_id}", response_class=HTMLResponse)
    def stack_page(request: Request, rover: str, sol: str, stack_id: str):
        stack, paths = known_stack(rover, _parse_sol(sol), stack_id)
        index = previews_of(paths)
        manifest = manifest_of(paths)
        frames: dict[str, list[str]] = {}
        maps: list[dict[str, str]] = []
        merged = None
        stretch = None
        if index is not None:
            n = index.n_images
            for prefix, _title in FRAME_VIEWS:
                names = [f"{prefix}_{i}" for i in range(n)]
                if all(name in index.files for name in names):
                    frames[prefix] = [preview_url(paths, index, name) for name in names]
            if "merged" in index.files:
                merged = preview_url(paths, index, "merged")
            maps = [
                {"name": name, "title": title, "url": preview_url(paths, index, name),
                 "colorbar": colorbar(index.stretch.get(name, {}))}
                for name, title in MAP_VIEWS
                if name in index.files
            ]
            stretch = index.stretch
        n_frames = index.n_images if index is not None else 0
        labels = [
            f"{i}: {stack.members[i] if i < len(stack.members) else 'frame ' + str(i)}"
            + (" (reference)" if i == stack.reference_index else "")
            for i in range(n_frames)
        ]
        base = f"/rovers/{rover}/sols/{stack.sol}/stacks/{stack_id}"
        registration = _registration_quality(paths.dir / "registered" / "registration.json")
        downloads = []
        if manifest is not None:
            for path, entry in sorted(manifest.products.items()):
                downloads.append(
                    {
                        "path": path,
                        "name": path.split("/", 3)[-1],
                        "product": entry.product,
                        "provenance_url": f"{base}/provenance.json?product={quote(path)}",
                    }
                )
        versions = [
            {"version": v.version, "n_images": v.n_images, "reason": v.reason,
             "superseded_at": v.superseded_at,
             "manifest_url": f"/files/{paths.relative(version_dir(paths, v.version))}"
             "/manifest.json"}
            for v in reversed(list_versions(paths))
        ]
        context = {
            "versions": versions,
            "mesh": _mesh_view(root, paths, manifest),
            "stack": stack,
            "note": status_note(stack),
            "views": [
                {"name": prefix, "title": title}
                for prefix, title in FRAME_VIEWS
                if prefix in frames
            ],
            "merged": merged,
            "registration": registration,
            "maps": maps,
            "stretch": stretch,
            "downloads": downloads,
            "manifest_url": f"/files/{paths.relative(paths.manifest)}" if manifest else None,
            "provenance_url": f"{base}/provenance.json" if manifest else None,
            "viewer": {
                "n": n_frames,
                "reference": stack.reference_index,
                "labels": labels,
                "frames": frames,
            },
        }
        return templates.TemplateResponse(request, "stack.html", context)

    @app.get("/rovers/{rover}/sols/{sol}/stacks/{stack_id}/plan", response_class=HTMLResponse)
    def plan_page(request: Request, rover: str, sol: str, stack_id: str):
        stack, paths = known_stack(rover, _parse_sol(sol), stack_id)
        folder = paths.relative(paths.dir)
        plan, reason = None, "No depth-from-focus map yet (it needs products with camera models)."
        depth = resolve_store_file(root, f"{folder}/merge/depth_mm.tif")
        if depth is not None:
            try:
                plan = plans.of(depth)
            except BadInputError as exc:
                reason = f"The depth map gives no relief: {exc.problem}"
        study = records.load(paths.plan / "compression.json", _StudyDocument)
        chart = resolve_store_file(root, f"{folder}/plan/compression.png")
        context = {
            "stack": stack,
            "stack_url": f"/rovers/{rover}/sols/{stack.sol}/stacks/{stack_id}",
            "taken_step_mm": _taken_step_mm(paths),
            "plan": plan,
            "no_plan_reason": reason,
            "study": study,
            "chart_url": f"/files/{folder}/plan/compression.png" if chart else None,
        }
        return templates.TemplateResponse(request, "plan.html", context)

    # -- data ---------------------------------------------------------------------------
    @app.get("/previews/{rover}/{sol}/{stack_id}/{name}.png")
    def preview(request: Request, rover: str, sol: str, stack_id: str, name: str, v: str = ""):
        _stack, paths = known_stack(rover, _parse_sol(sol), stack_id)
        index = previews_of(paths)
        entry = index.files.get(name) if index is not None else None
        if entry is None:
            raise HTTPException(404, f"no preview {name!r} for stack {stack_id}")
        etag = f'"{entry.sha256}"'
        cache = _IMMUTABLE if v and entry.sha256.startswith(v) else "no-cache"
        headers = {"ETag": etag, "Cache-Control": cache}
        if etag in _etags(request.headers.get("if-none-match", "")):
            return Response(status_code=304, headers=headers)
        file = resolve_store_file(root, entry.path)
        if file is None:
            raise HTTPException(404, f"preview file of {name!r} is missing")
        return Response(file.read_bytes(), media_type="image/png", headers=headers)

    @app.get("/rovers/{rover}/sols/{sol}/stacks/{stack_id}/provenance.json")
    def provenance(rover: str, sol: str, stack_id: str, product: str | None = None):
        _stack, paths = known_stack(rover, _parse_sol(sol), stack_id)
        manifest = manifest_of(paths)
        if manifest is None:
            raise HTTPException(404, f"stack {stack_id} has no manifest yet")
        if product is None:
            body: dict[str, Any] = manifest.model_dump(mode="json")
        elif product in manifest.products:
            body = manifest.products[product].model_dump(mode="json")
        else:
            raise HTTPException(404, f"no product {product!r} in stack {stack_id}")
        filename = f"{stack_id}_provenance.json"
        if product is not None:
            filename = f"{stack_id}_{product.rsplit('/', 1)[-1]}.provenance.json"
        headers = {"Content-Disposition": f'attachment; filename="{filename}"'}
        return JSONResponse(body, headers=headers)

    @app.get("/files/{relpath:path}")
    def store_file(relpath: str):
        file = resolve_store_file(root, relpath)
        if file is None:
            raise HTTPException(404, "no such file in the store")
        media_type = mimetypes.guess_type(file.name)[0] or "application/octet-stream"
        return FileResponse(file, media_type=media_type, filename=file.name)

    return app


_UNIT_NAMES = {"px": "px", "mm": "mm", "index": "image index"}


def colorbar(stretch: dict[str, Any]) -> dict[str, Any] | None:
    """What a map's colour bar shows: the value at black, in between and at white, and units.

    Parameters
    ----------
    stretch : dict
        The map's entry of ``previews.json`` (``low``/``high``/``units``, or a binary mask's
        ``shadow_value``/``lit_value``).

    Returns
    -------
    dict or None
        ``{"ticks": [label, ...] (black to white), "units": str}``; None when the map has no
        recorded stretch.
    """
    if stretch.get("method") == "binary":
        return {"ticks": ["lit", "shadow"], "units": ""}
    if "low" not in stretch or "high" not in stretch:
        return None
    low, high = float(stretch["low"]), float(stretch["high"])
    units = str(stretch.get("units") or "")
    if units == "index":  # one tick per image: the winner's index is exact
        count = int(round(high - low)) + 1
        ticks = [str(int(round(low)) + k) for k in range(count)] if count <= 12 else [
            str(int(round(v))) for v in np.linspace(low, high, 5)]
    else:
        span = abs(high - low)
        digits = 0 if span >= 50 else 1 if span >= 5 else 2 if span >= 0.5 else 3
        ticks = [f"{v:.{digits}f}" for v in np.linspace(low, high, 5)]
    return {"ticks": ticks, "units": _UNIT_NAMES.get(units, units)}


def _quarantine_notes(root: Path) -> list[dict[str, Any]]:
    """The notes of ``<store>/quarantine/`` (what was set aside and why), newest first."""
    folder = root / QUARANTINE_DIR
    if not folder.is_dir():
        return []
    notes = []
    for path in folder.glob("*.json"):
        try:
            note = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
        copy = note.get("copy")
        notes.append({
            "source": note.get("source", "?"), "reason": note.get("reason", "?"),
            "sha256": note.get("sha256"), "copy_url": f"/files/{copy}" if copy else None,
            "mtime": path.stat().st_mtime,
        })
    return sorted(notes, key=lambda n: (-n["mtime"], n["source"]))


def _camera_view(root: Path, stereo_record: str) -> dict | None:
    """The viewer's start: a pair's left camera axis and image "down" (from its stereo.json)."""
    record = resolve_store_file(root, stereo_record)
    if record is None:
        return None
    try:
        document = json.loads(record.read_text())
    except (OSError, ValueError):
        return None
    model = document.get("left_model")
    if not (isinstance(model, dict) and {"A", "V"} <= set(model)):
        return None
    a, v = model["A"], model["V"]
    # image "down" is V minus its component along A (the CAHV V = vs * down + vc * A)
    along = sum(x * y for x, y in zip(v, a, strict=True))
    return {"axis": a, "down": [x - along * y for x, y in zip(v, a, strict=True)]}


def _read_json(root: Path, relpath: str) -> dict:
    path = resolve_store_file(root, relpath)
    try:
        document = json.loads(path.read_text()) if path is not None else {}
    except (OSError, ValueError):
        document = {}
    return document if isinstance(document, dict) else {}


def _mesh_view(root: Path, paths: StackPaths, manifest: Manifest | None) -> dict | None:
    """The 3-D viewer's data: a stereo pair's mesh, a mosaic's meshes or a draped terrain (GLB
    URL, the camera to start from, and for a mosaic each mesh's confidence and flags, for a
    terrain each image's share)."""
    if manifest is None:
        return None
    found = {p.split("/", 3)[-1]: p for p in manifest.products}
    if "stereo/mesh.glb" in found:
        glb = found["stereo/mesh.glb"]
        return {"kind": "mesh", "title": "3-D mesh", "url": f"/files/{glb}",
                "hint": "Textured with the left image, in the camera models' frame (metres).",
                "camera": _camera_view(root, glb.rsplit("/", 1)[0] + "/stereo.json")}
    if "mosaic/mosaic.glb" in found:
        poses = _read_json(root, found.get("mosaic/poses.json", ""))
        meshes = []
        for entry in poses.get("meshes", []):
            stack_id = str(entry.get("stack_id", "?"))
            meshes.append({
                "stack_id": stack_id,
                "url": f"/rovers/{paths.rover}/sols/{paths.sol}/stacks/{stack_id}",
                "confidence": entry.get("confidence"), "source": entry.get("source"),
                "uncertainty_um": entry.get("uncertainty_um"),
                "reliable": bool(entry.get("reliable")), "flags": entry.get("flags", [])})
        first = poses.get("meshes", [{}])[0].get("path", "") if poses.get("meshes") else ""
        return {"kind": "mosaic", "title": "3-D mosaic", "url":
                f"/files/{found['mosaic/mosaic.glb']}",
                "hint": "Every pair's mesh placed by the registration, in the frame of the "
                        "first pair's mesh (metres).",
                "camera": _camera_view(root, first.rsplit("/", 1)[0] + "/stereo.json")
                if first else None,
                "meshes": meshes, "missing": poses.get("missing", {})}
    if "drape/draped.glb" in found:
        record = _read_json(root, found.get("drape/drape.json", ""))
        images = [{"name": str(im.get("path", "?")).rsplit("/", 1)[-1],
                   "textured": im.get("vertices_textured"),
                   "blended": im.get("vertices_blended"),
                   "occluded": im.get("vertices_occluded"),
                   "resolution_um": (im.get("ground_resolution_m") or {}).get("median")}
                  for im in record.get("images", [])]
        for im in images:
            if im["resolution_um"] is not None:
                im["resolution_um"] = im["resolution_um"] * 1e6
        return {"kind": "terrain", "title": "Draped terrain", "url":
                f"/files/{found['drape/draped.glb']}",
                "hint": f"The MI images of frame {record.get('frame', '?')} on the terrain "
                        "mesh, each vertex from its finest unoccluded view (metres).",
                "camera": None, "images": images, "terrain": record.get("terrain", {})}
    return None


def _etags(header: str) -> set[str]:
    return {tag.strip().removeprefix("W/") for tag in header.split(",") if tag.strip()}
