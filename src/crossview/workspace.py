"""The workspace: one object that owns every path of a project (like OpenSfM's DataSet).

Layout (DESIGN.md):
    config.yaml, log.txt
    inputs/satellite/*.tif, inputs/ground/{*.mp4, frames/, gps.csv}
    truth/                  read only by `evaluate` and `bench`
    satellite/ ground/ registration/ mesh/ texture/ evaluation/   one folder per stage
Stages ask this object for paths; no other module builds a workspace path by hand.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crossview.config import Config, load_config

IMAGE_EXTS = (".tif", ".tiff", ".ntf", ".jp2")
VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv")
FRAME_EXTS = (".jpg", ".jpeg", ".png")

STAGE_DIRS = {
    "satellite": "satellite",
    "ground": "ground",
    "register": "registration",
    "mesh": "mesh",
    "texture": "texture",
    "evaluate": "evaluation",
}


@dataclass(frozen=True)
class Workspace:
    root: Path
    # Pipeline stages get a workspace with truth_allowed=False: only `evaluate`
    # and `bench` may look at the truth, and this makes a slip loud.
    truth_allowed: bool = True

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root).resolve())

    # --- top level -------------------------------------------------------
    @property
    def config_path(self) -> Path:
        return self.root / "config.yaml"

    @property
    def log_path(self) -> Path:
        return self.root / "log.txt"

    def load_config(self) -> Config:
        return load_config(self.config_path)

    def stage_dir(self, stage: str) -> Path:
        return self.root / STAGE_DIRS[stage]

    def report_path(self, stage: str) -> Path:
        return self.stage_dir(stage) / "report.json"

    # --- inputs ----------------------------------------------------------
    @property
    def satellite_inputs(self) -> Path:
        return self.root / "inputs" / "satellite"

    @property
    def ground_inputs(self) -> Path:
        return self.root / "inputs" / "ground"

    def satellite_images(self) -> list[Path]:
        d = self.satellite_inputs
        if not d.is_dir():
            return []
        return sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTS and not p.name.startswith("."))

    def ground_videos(self) -> list[Path]:
        d = self.ground_inputs
        if not d.is_dir():
            return []
        return sorted(p for p in d.iterdir() if p.suffix.lower() in VIDEO_EXTS and not p.name.startswith("."))

    def ground_frames(self) -> list[Path]:
        d = self.ground_inputs / "frames"
        if not d.is_dir():
            return []
        return sorted(p for p in d.iterdir() if p.suffix.lower() in FRAME_EXTS and not p.name.startswith("."))

    @property
    def gps_path(self) -> Path:
        return self.ground_inputs / "gps.csv"

    # --- truth (evaluate / bench only) -------------------------------------
    @property
    def truth_dir(self) -> Path:
        if not self.truth_allowed:
            raise PermissionError("pipeline stages must not read WS/truth/")
        return self.root / "truth"

    def without_truth(self) -> "Workspace":
        return Workspace(self.root, truth_allowed=False)

    def truth(self, name: str) -> Path:
        """dsm.tif, mesh.ply, trajectory.tum, intrinsics.json, buildings.geojson, ..."""
        return self.truth_dir / name

    # --- satellite ---------------------------------------------------------
    def satellite(self, name: str) -> Path:
        """dsm.tif, ortho.tif, pan_ortho.tif, ndvi.tif, cloud.las, pairs.json"""
        return self.stage_dir("satellite") / name

    def satellite_pair_dir(self, index: int) -> Path:
        return self.stage_dir("satellite") / f"pair_{index:02d}"

    # --- ground --------------------------------------------------------------
    def ground(self, name: str) -> Path:
        """sparse/, trajectory.tum, intrinsics.json, dense.las, dense.vis.npz"""
        return self.stage_dir("ground") / name

    # --- registration ----------------------------------------------------------
    def registration(self, name: str) -> Path:
        """buildings_over.geojson, buildings_ground.geojson, transforms.json,
        ground_registered.las, cameras/, trajectory_utm.tum, fused.las, dsm_combined.tif"""
        return self.stage_dir("register") / name

    # --- mesh / texture / evaluation -----------------------------------------------
    def mesh(self, name: str) -> Path:
        """mesh.ply, offset.json"""
        return self.stage_dir("mesh") / name

    def texture(self, name: str) -> Path:
        """model.obj, model.mtl, textures/, model.glb, viewer.html"""
        return self.stage_dir("texture") / name

    def evaluation(self, name: str) -> Path:
        """metrics.json, report.html, figures/"""
        return self.stage_dir("evaluate") / name

    def contains(self, path: str | Path) -> bool:
        """True when `path` resolves inside the workspace (the viewer refuses the rest)."""
        try:
            Path(path).resolve().relative_to(self.root)
            return True
        except ValueError:
            return False
