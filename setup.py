"""The viewer's three.js goes into the wheel at build time, from the committed lockfile
(src/scanrig/web/package-lock.json): `scanrig serve` then needs no npm and no CDN. Only
the files the page imports are shipped (about 2 MB of three's 24 MB). Everything else
about the package is in pyproject.toml."""
import shutil
import subprocess
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

WEB = Path(__file__).parent / "src" / "scanrig" / "web"
# what web/static/app.js imports, and what those import
VIEWER_FILES = ("LICENSE", "package.json", "build/three.module.js", "build/three.core.js",
                "examples/jsm/loaders/GLTFLoader.js", "examples/jsm/controls/OrbitControls.js",
                "examples/jsm/utils/BufferGeometryUtils.js", "examples/jsm/utils/SkeletonUtils.js")


class BuildWithViewer(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):  # an editable install serves src/scanrig/web itself
            return
        three = WEB / "node_modules" / "three"
        if not (three / "build" / "three.module.js").exists():
            try:
                subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=WEB, check=True, capture_output=True)
            except (OSError, subprocess.CalledProcessError) as error:
                print(f"warning: the wheel is built without the viewer's three.js (npm ci failed: {error}); "
                      "`scanrig serve` will ask for --web-dir", file=sys.stderr)
                return
        target = Path(self.build_lib) / "scanrig" / "web" / "node_modules" / "three"
        for name in VIEWER_FILES:
            (target / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(three / name, target / name)


setup(cmdclass={"build_py": BuildWithViewer})
