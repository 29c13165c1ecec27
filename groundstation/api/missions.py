"""``/api/missions``: mission logs in ``settings.log_dir`` and their reports.

The catalogue comes from ``groundstation.logs.catalog.list_missions(dir)`` (the log helper's
module), imported lazily: without it the list is empty and says why.
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from typing import Any

from fastapi import APIRouter, HTTPException
from fastapi.responses import FileResponse

from groundstation.api.deps import error_responses, Ctx, Viewer
from groundstation.state import jsonable

log = logging.getLogger(__name__)
router = APIRouter(prefix="/api/missions", tags=["missions"], responses=error_responses(400, 401, 403, 404))

_SERVED_SUFFIXES = {".html", ".mcap", ".json", ".png", ".jpg", ".svg", ".csv", ".txt"}


def _log_dir(ctx: Any) -> Path | None:
    d = ctx.settings.log_dir
    return Path(d).resolve() if d else None


@router.get("", summary="Mission logs and report links")
def list_missions(ctx: Ctx, _: Viewer) -> dict[str, Any]:
    d = _log_dir(ctx)
    if d is None:
        return {"log_dir": None, "missions": [], "reason": "no log directory configured (--log-dir)"}
    if not d.is_dir():
        return {"log_dir": str(d), "missions": [], "reason": f"{d} is not a directory"}
    try:
        catalog = importlib.import_module("groundstation.logs.catalog")
        fn = getattr(catalog, "list_missions")
    except (ImportError, AttributeError) as exc:
        files = sorted(p.name for p in d.iterdir() if p.suffix in (".mcap", ".html"))
        return {"log_dir": str(d), "missions": [{"name": f, "file": f"/api/missions/files/{f}"} for f in files],
                "reason": f"mission catalogue unavailable ({exc}); listing files"}
    try:
        missions = fn(d)
    except Exception as exc:  # the catalogue failing must not take the page down
        log.exception("listing missions in %s failed", d)
        return {"log_dir": str(d), "missions": [], "reason": f"listing failed: {exc}"}
    return {"log_dir": str(d), "missions": jsonable(list(missions)), "reason": ""}


@router.get("/files/{name:path}", summary="A file of the log directory (report, log)")
def mission_file(name: str, ctx: Ctx, _: Viewer) -> FileResponse:
    d = _log_dir(ctx)
    if d is None:
        raise HTTPException(404, "no log directory configured")
    if ".." in Path(name).parts or name.startswith("/"):
        raise HTTPException(400, "file name must be relative to the log directory")
    p = (d / name).resolve()
    if d not in p.parents or not p.is_file():
        raise HTTPException(404, f"no file {name!r} in the log directory")
    if p.suffix.lower() not in _SERVED_SUFFIXES:
        raise HTTPException(403, f"files of type {p.suffix!r} are not served")
    return FileResponse(p)


@router.get("/current/report", summary="The report of this run's mission (recorded, or replayed), built now")
async def current_report(ctx: Ctx, _: Viewer) -> FileResponse:
    from starlette.concurrency import run_in_threadpool

    recorder = getattr(ctx, "recorder", None)
    path = getattr(recorder, "path", None) or getattr(ctx.replay, "path", None)
    if not path:
        raise HTTPException(404, "this ground station is not recording (start it with --record)")
    if recorder is not None:
        await run_in_threadpool(recorder.flush, 5.0)

    def build() -> Any:
        from groundstation.logs.report import build_report

        return build_report(path)

    try:
        res = await run_in_threadpool(build)
    except Exception as exc:  # a report failing must not take the page down
        log.exception("building the report of %s failed", path)
        raise HTTPException(500, f"the report of {Path(path).name} could not be built: {exc}") from exc
    if not res.ok:
        raise HTTPException(404, f"no report for {Path(path).name}: {res.reason}")
    return FileResponse(res.output, media_type="text/html", headers={"Cache-Control": "no-store"})
