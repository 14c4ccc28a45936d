"""A data module over generated scenarios: the embedded default of the demo, tests and benchmarks.

On first use it writes ``num_scenes`` generated scenarios in the official AV1 or AV2 layout under
``root`` (:func:`proin_pyg.data.synthetic.generate`), then behaves exactly like
:class:`ScenarioDataModule` over real data: same readers, same processing, same loaders. A root
holding files that generation did not write (real data) is refused, never written over.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from tqdm.auto import tqdm

from proin_pyg.timing import phase

from .datamodule import ScenarioDataModule
from .synthetic.output import MARKER, check_owned

__all__ = ["GeneratedDataModule", "MARKER"]


def generated_split(format: str, key: str, name: str | None) -> str | None:
    """The folder of split ``name`` in a generated ``format`` root (``test`` is AV1's ``test_obs``).

    Raises:
        ValueError: ``name`` is no split generation writes; names the ones it writes.
    """
    from proin_pyg.data.synthetic import split_folder

    if name is None:
        return None
    folders = {split: split_folder(format, split) for split in ("train", "val", "test")}
    if name in folders.values():
        return name
    if name in folders:
        return folders[name]
    raise ValueError(f"{key}={name!r}: a generated {format} root holds the splits "
                     f"{', '.join(folders.values())}; set {key} to one of them (the test split has "
                     "observed steps only: val to evaluate on futures)")


class GeneratedDataModule(ScenarioDataModule):
    """:class:`ScenarioDataModule` whose root is generated when absent.

    Args:
        format: ``"av1"`` or ``"av2"`` files.
        root: where the files go (default ``data/synthetic/<format>``).
        num_scenes: scenes in all, split 80/10/10 into train/val/test.
        seed: generator seed (same seed, same files).
        generate_workers: processes used to generate.
        test_split: the generated split to test on: ``test`` (the default; AV1 writes it as
            ``test_obs``) holds observed steps only, like the real test splits: set ``val`` to
            test on futures.
        **kwargs: everything :class:`ScenarioDataModule` takes (batch size, radii, augmentation...)
            except ``dataset_class``, which follows ``format``. Split names (``train_split``,
            ``val_split``, ``predict_split``) are among the generated ones (``train``, ``val``,
            ``test``, and for AV1 ``test_obs``); another is refused naming the ones written.
    """

    def __init__(self, format: Literal["av1", "av2"] = "av1", root: str | None = None,
                 num_scenes: int = 1000, seed: int = 0, generate_workers: int = 1,
                 test_split: str | None = "test", **kwargs: Any) -> None:
        from proin_pyg.data.synthetic import check_args

        check_args(format, num_scenes, seed, city=False)  # one line before any work
        # local names, not only kwargs: save_hyperparameters reads this frame's values
        test_split = generated_split(format, "test_split", test_split)
        for key in ("train_split", "val_split", "predict_split"):
            if key in kwargs:
                kwargs[key] = generated_split(format, key, kwargs[key])
        root = root or f"data/synthetic/{format}"
        # the format decides the dataset class (and with it the dilations default and the readers)
        kwargs["dataset_class"] = "Argoverse1Dataset" if format == "av1" else "Argoverse2Dataset"
        super().__init__(root=root, test_split=test_split, **kwargs)
        self.format, self.num_scenes, self.seed = format, num_scenes, seed
        self.generate_workers = generate_workers

    def generated_args(self) -> dict[str, Any]:
        return {"format": self.format, "num_scenes": self.num_scenes, "seed": self.seed}

    def ensure_generated(self) -> Path:
        """Generate the scenarios unless ``root`` already holds the same ones."""
        from proin_pyg.data.synthetic import generate

        root = Path(self.hparams.root)
        marker = check_owned(root)  # FileExistsError naming a file generation did not write
        if marker is not None and marker.get("complete"):
            found = {k: marker.get(k) for k in self.generated_args()}
            if found != self.generated_args():
                raise ValueError(f"{root} holds generated scenarios made with {found}, not "
                                 f"{self.generated_args()}: delete the folder or choose another root")
            return root
        with phase(self.trainer, "generation"), \
                tqdm(total=self.num_scenes, desc=f"generating {self.format} scenarios", unit="scene") as bar:
            generate(self.format, root, self.num_scenes, seed=self.seed, workers=self.generate_workers,
                     progress=lambda n: bar.update(n - bar.n))
        return root

    def prepare_data(self) -> None:
        self.ensure_generated()
        super().prepare_data()

    def setup(self, stage: str | None = None) -> None:
        self.ensure_generated()
        super().setup(stage)
