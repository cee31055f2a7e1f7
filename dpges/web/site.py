"""The files of a viewer site, as ``dpges serve`` serves them and ``dpges export-web`` writes them.

Layout (URL path -> content)::

    index.html, *.js, *.css        the viewer (dpges/web/static, regular files only)
    shaders/<name>                 the GLSL files of the desktop renderer (dpges/render/shaders)
    programs.json                  how to assemble them: per-target headers, the shared
                                   constants as #define lines, the file list of each program
    viewer-config.json             {"url": "<the model's file name>"}: what the page opens
                                   when its URL has no ?url=
    <model file name>              the model (model.ply, or the web format model.dpweb)

Nothing else exists on a site: a server looks paths up in this table, so no request can
reach another file (no directory listing, no ``..``, no link out of the package).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from dpges.kernels.constants import glsl_defines
from dpges.render.glsl import HEADERS, PROGRAMS, SHADER_DIR

__all__ = ["STATIC_DIR", "SiteFile", "site_files", "programs_json", "CONTENT_TYPES"]

STATIC_DIR = Path(__file__).resolve().parent / "static"

CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8",
    ".json": "application/json", ".glsl": "text/plain; charset=utf-8", ".vert": "text/plain; charset=utf-8",
    ".frag": "text/plain; charset=utf-8", ".ply": "application/octet-stream", ".dpweb": "application/octet-stream",
    ".png": "image/png", ".svg": "image/svg+xml",
}


@dataclass(frozen=True)
class SiteFile:
    """One file of the site: bytes held in memory, or a path on disk (read when requested)."""

    path: Path | None = None
    data: bytes | None = None
    name: str = ""
    """URL name of an in-memory file (its suffix gives the content type; default JSON)."""

    @property
    def content_type(self) -> str:
        suffix = self.path.suffix.lower() if self.path is not None else (Path(self.name).suffix.lower() or ".json")
        return CONTENT_TYPES.get(suffix, "application/octet-stream")

    def size(self) -> int:
        return len(self.data) if self.data is not None else self.path.stat().st_size


def programs_json() -> bytes:
    """How the page assembles each program, from the same sources as ``dpges.render.glsl``."""
    doc = {
        "headers": HEADERS,
        "constants": glsl_defines(),
        "programs": {name: {"vertex": list(vs), "fragment": list(fs)} for name, (vs, fs) in PROGRAMS.items()},
    }
    return json.dumps(doc, indent=1).encode()


def _regular_files(folder: Path) -> dict[str, Path]:
    out = {}
    for p in sorted(folder.iterdir()):
        # regular files only, and only ones that really live in the folder (no link out of it)
        if p.is_file() and not p.is_symlink() and p.resolve().parent == folder.resolve():
            out[p.name] = p
    return out


def site_files(model: Path | None, model_name: str | None = None) -> dict[str, SiteFile]:
    """URL path (no leading slash) -> SiteFile for a site showing ``model`` (None: no model)."""
    files: dict[str, SiteFile] = {name: SiteFile(path=p) for name, p in _regular_files(STATIC_DIR).items()}
    shader_names = sorted({f for vs, fs in PROGRAMS.values() for f in (*vs, *fs)})
    for name in shader_names:
        files[f"shaders/{name}"] = SiteFile(path=SHADER_DIR / name)
    files["programs.json"] = SiteFile(data=programs_json(), name="programs.json")
    if model is not None:
        model = Path(model)
        name = model_name or model.name
        files[name] = SiteFile(path=model)
        files["viewer-config.json"] = SiteFile(data=json.dumps({"url": name}).encode(), name="viewer-config.json")
    else:
        files["viewer-config.json"] = SiteFile(data=b"{}", name="viewer-config.json")
    return files
