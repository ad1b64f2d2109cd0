"""Minari datasets: write our own collections atomically, read any dataset by id or path."""

from __future__ import annotations

import os
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np

from sb3_dfbt.data.episodes import Episode


def datasets_root(root: str | os.PathLike | None = None) -> Path:
    """Where Minari keeps datasets: ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``.

    Always absolute: Minari joins a relative root onto itself when it sizes the files.
    """
    if root is not None:
        return Path(root).resolve()
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets")).resolve()


def write_minari_dataset(
    dataset_id: str,
    episodes: list[Episode],
    env_id: str,
    *,
    root: str | os.PathLike | None = None,
    algorithm_name: str | None = None,
    description: str | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``episodes`` as the Minari dataset ``dataset_id`` under ``root``; returns its folder.

    The dataset is built in a temporary folder beside its destination and moved into place in
    one rename, so a crash never leaves a half-written dataset under the real id.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    if not episodes:
        raise ValueError(f"no episodes to write for {dataset_id!r}")
    root_path = datasets_root(root)
    dest = root_path / dataset_id
    if dest.exists() and not overwrite:
        raise FileExistsError(f"dataset {dataset_id!r} already exists at {dest}; pass overwrite=True (--overwrite) to replace it")
    root_path.mkdir(parents=True, exist_ok=True)
    buffers = [
        EpisodeBuffer(
            id=i,
            observations=ep.observations,
            actions=ep.actions,
            rewards=ep.rewards,
            terminations=np.r_[np.zeros(len(ep) - 1, bool), ep.terminated],
            truncations=np.r_[np.zeros(len(ep) - 1, bool), ep.truncated],
        )
        for i, ep in enumerate(episodes)
    ]
    tmp_root = Path(tempfile.mkdtemp(prefix=".sb3-dfbt-", dir=root_path))
    previous = os.environ.get("MINARI_DATASETS_PATH")
    try:
        os.environ["MINARI_DATASETS_PATH"] = str(tmp_root)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # Minari nags about optional author metadata
            minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=env_id,
                algorithm_name=algorithm_name,
                description=description,
                author="sb3-dfbt",
                data_format="hdf5",
            )
        dest.parent.mkdir(parents=True, exist_ok=True)
        built = tmp_root / dataset_id
        if dest.exists():
            trash = Path(tempfile.mkdtemp(prefix=".sb3-dfbt-old-", dir=root_path))
            os.replace(dest, trash / "old")
            os.replace(built, dest)
            shutil.rmtree(trash)
        else:
            os.replace(built, dest)
        namespace_meta = tmp_root / Path(dataset_id).parent / "namespace_metadata.json"
        if namespace_meta.exists() and not (dest.parent / "namespace_metadata.json").exists():
            os.replace(namespace_meta, dest.parent / "namespace_metadata.json")
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous
        shutil.rmtree(tmp_root, ignore_errors=True)
    return dest


def _data_path(dataset: str | os.PathLike, root: str | os.PathLike | None) -> Path:
    path = Path(dataset)
    for candidate in (path, path / "data", datasets_root(root) / str(dataset) / "data"):
        if (candidate / "metadata.json").is_file():
            return candidate
    raise FileNotFoundError(
        f"no Minari dataset at {dataset!r} (looked for it as a folder and as an id under {datasets_root(root)}). "
        f"Collect one with `sb3-dfbt collect`, or download a hosted one with `minari download {dataset}`."
    )


def load_episodes(dataset: str | os.PathLike, *, root: str | os.PathLike | None = None) -> tuple[list[Episode], dict]:
    """Read a Minari dataset, by folder path or by id under ``root``, as a list of :class:`Episode`.

    Returns the episodes and a small metadata dict (``dataset_id``, ``env_id``, ``path``).
    Only Box observation and action spaces are supported (as for the delay wrapper).
    """
    import minari

    data_path = _data_path(dataset, root)
    ds = minari.MinariDataset(data_path)
    episodes = []
    for ep in ds.iterate_episodes():
        if isinstance(ep.observations, dict):
            raise TypeError(f"{data_path}: Dict observations are not supported; flatten them when collecting")
        terms, truncs = np.asarray(ep.terminations), np.asarray(ep.truncations)
        episodes.append(
            Episode(
                observations=np.asarray(ep.observations).reshape(len(ep.observations), -1),
                actions=np.asarray(ep.actions),
                rewards=np.asarray(ep.rewards),
                terminated=bool(terms[-1]) if len(terms) else False,
                truncated=bool(truncs[-1]) if len(truncs) else False,
            )
        )
    env_spec = ds.spec.env_spec
    meta = {
        "dataset_id": ds.spec.dataset_id,
        "env_id": env_spec.id if env_spec is not None else None,
        "path": str(data_path),
    }
    return episodes, meta
