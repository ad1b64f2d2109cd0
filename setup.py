"""Ships ``sb3_dfbt_zoo.pth`` into site-packages (the rl-zoo3 hook, see ``_sb3_dfbt_zoo.py``),
and the rl-zoo3 configs of ``hyperparams/`` into the package (the zoo's default ``--conf-file``).

Everything else about the package is in ``pyproject.toml``. A ``.pth`` file has to sit at the
top of the wheel, which ``pyproject.toml`` alone cannot express, for normal and editable
installs alike. Editable installs read ``hyperparams/`` from the checkout.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.editable_wheel import editable_wheel

HERE = Path(__file__).resolve().parent
PTH = HERE / "sb3_dfbt_zoo.pth"
CONFIGS = sorted((HERE / "hyperparams").glob("*.yml"))


class BuildPyWithPth(build_py):
    def _extra(self) -> list[tuple[Path, Path]]:
        configs = [(c, Path(self.build_lib, "sb3_dfbt", "zoo", "hyperparams", c.name)) for c in CONFIGS]
        return [(PTH, Path(self.build_lib, PTH.name)), *configs]

    def run(self) -> None:
        super().run()
        if not self.editable_mode:
            for source, target in self._extra():
                self.mkpath(str(target.parent))
                self.copy_file(str(source), str(target), preserve_mode=False)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        extra = [] if self.editable_mode else [str(t) for _, t in self._extra()]
        return [*super().get_outputs(include_bytecode), *extra]


class EditableWheelWithPth(editable_wheel):
    """An editable wheel maps the packages to the source tree; the .pth file goes in as a file."""

    def _create_wheel_file(self, bdist_wheel):
        from wheel.wheelfile import WheelFile

        path = super()._create_wheel_file(bdist_wheel)
        with WheelFile(path, "r") as whl:
            members = {name: whl.read(name) for name in whl.namelist() if not name.endswith(".dist-info/RECORD")}
        with WheelFile(path, "w") as whl:
            for name, data in members.items():
                whl.writestr(name, data)
            whl.writestr(PTH.name, PTH.read_bytes())
        return path


setup(cmdclass={"build_py": BuildPyWithPth, "editable_wheel": EditableWheelWithPth})
