"""Ships ``sb3_dfbt_zoo.pth`` into site-packages (the rl-zoo3 hook, see ``_sb3_dfbt_zoo.py``).

Everything else about the package is in ``pyproject.toml``. A ``.pth`` file has to sit at the
top of the wheel, which ``pyproject.toml`` alone cannot express, for normal and editable
installs alike.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.editable_wheel import editable_wheel

PTH = Path(__file__).resolve().parent / "sb3_dfbt_zoo.pth"


class BuildPyWithPth(build_py):
    def run(self) -> None:
        super().run()
        self.copy_file(str(PTH), str(Path(self.build_lib, PTH.name)), preserve_mode=False)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        return [*super().get_outputs(include_bytecode), str(Path(self.build_lib, PTH.name))]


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
