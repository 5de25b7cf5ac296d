"""Model store: a registry of the pretrained files carpe uses, resolved by name and checked by sha256.

Resolution order for a file name:
  1. the folder named by the CARPE_MODELS environment variable (one that is not a folder is an error),
  2. the cache folder (CARPE_CACHE, default ~/.cache/carpe/models), where `carpe models pull` stores,
  3. a `shared/models` folder beside the project checkout or the working directory, when present,
  4. a download from the registry URL (only by `carpe models pull` or `resolve(download=True)`).
Every resolved file is checked against its sha256 before use; a mismatch is an error, never a warning.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from carpe.errors import ModelError
from carpe.files import atomic_output


@dataclass(frozen=True)
class ModelEntry:
    name: str
    filename: str
    sha256: str
    url: str
    licence: str
    kind: str  # detector / reid / face-detector / face-embedding
    description: str
    package: str = ""  # a Python package whose models/ folder ships the file (searched last)


REGISTRY: dict[str, ModelEntry] = {
    entry.name: entry
    for entry in (
        ModelEntry(
            "yolox_nano_416x416",
            "yolox_nano_416x416.onnx",
            "695e750a5d5754bb5a8d5325643b59282191a7e7a564e435a415fd3c578eab14",
            "https://github.com/Megvii-BaseDetection/YOLOX/releases/download/0.1.1rc0/yolox_nano.onnx",
            "Apache-2.0",
            "detector",
            "YOLOX-nano COCO detector, 416x416, raw grid output",
        ),
        ModelEntry(
            "nanodet_m_320",
            "nanodet_m_320.onnx",
            "88e9fb97a54bb0030127ad323a10f88b4531b6aa82617e7ef79e35ffcc9bb3e1",
            "https://github.com/RangiLyu/nanodet/releases/download/v0.0.1/nanodet_m.onnx",
            "Apache-2.0",
            "detector",
            "NanoDet-m COCO detector, 320x320",
        ),
        ModelEntry(
            "light_person_detector_192",
            "light_person_detector_192.onnx",
            "4bf5f704cd3bd900645a4303e0934ede13d9fb2135058b38005f4c2886c68576",
            "https://github.com/PINTO0309/PINTO_model_zoo",
            "Apache-2.0",
            "detector",
            "one-class person detector, 192x192",
        ),
        ModelEntry(
            "osnet_x0_25_msmt17",
            "osnet_x0_25_msmt17.pth",
            "6f57607fed9f502b9efed546108132ee715df5a5b6e6932c6269bacb47f59f99",
            "https://kaiyangzhou.github.io/deep-person-reid/MODEL_ZOO",
            "MIT (torchreid); weights under MSMT17 research terms",
            "reid",
            "OSNet x0.25 trained on MSMT17, torchreid state_dict, 512-d",
        ),
        ModelEntry(
            "osnet_x0_25_market1501",
            "osnet_x0_25_market1501.pth",
            "c0ff09177a21417a19bc73bbf5af4eb5d2b097c2074ed35e67819ee6cd93612c",
            "https://kaiyangzhou.github.io/deep-person-reid/MODEL_ZOO",
            "MIT (torchreid); weights under Market-1501 research terms",
            "reid",
            "OSNet x0.25 trained on Market-1501, torchreid state_dict, 512-d",
        ),
        ModelEntry(
            "osnet_x0_25_msmt17_onnx",
            "osnet_x0_25_msmt17.onnx",
            "c61799fb79be8959f950590604c6d7a097c7c0aac7aca2baa49b09406ecb5829",
            "https://github.com/mikel-brostrom/boxmot",
            "MIT (torchreid); weights under MSMT17 research terms",
            "reid",
            "ONNX export of OSNet x0.25 MSMT17 (batch fixed to 1), 512-d",
        ),
        ModelEntry(
            "person-reidentification-retail-0248",
            "person-reidentification-retail-0248.onnx",
            "43891ce644ff6f4c70cce150028e44d6cf3d150cb5a3eb75bf69bfaef0ebe789",
            "https://github.com/openvinotoolkit/open_model_zoo/tree/master/models/intel/person-reidentification-retail-0248",
            "Apache-2.0",
            "reid",
            "Intel OMZ person re-ID, NHWC BGR 256x128, 256-d",
        ),
        ModelEntry(
            "person-reidentification-retail-0287",
            "person-reidentification-retail-0287.onnx",
            "f35a22885b93aa0c249d665b4cf5510d08ded92f814694c3c2fec0112b0d3a56",
            "https://github.com/openvinotoolkit/open_model_zoo/tree/master/models/intel/person-reidentification-retail-0287",
            "Apache-2.0",
            "reid",
            "Intel OMZ person re-ID, NHWC BGR 256x128, 256-d",
        ),
        ModelEntry(
            "person-reidentification-retail-0288",
            "person-reidentification-retail-0288.onnx",
            "f3966d905e7232026aa8b814c328231a7b45c5b6b4dd32f886894223c4441b80",
            "https://github.com/openvinotoolkit/open_model_zoo/tree/master/models/intel/person-reidentification-retail-0288",
            "Apache-2.0",
            "reid",
            "Intel OMZ person re-ID, NHWC BGR 256x128, 256-d",
        ),
        ModelEntry(
            "face_detection_yunet_2026may",
            "face_detection_yunet_2026may.onnx",
            "ebafce4e3c118d6554634be5c27ab333b4c047a9a8c3faf1d7cf93101c22f0f0",
            "https://github.com/opencv/opencv_zoo/tree/main/models/face_detection_yunet",
            "MIT",
            "face-detector",
            "YuNet face detector for cv2.FaceDetectorYN",
        ),
        ModelEntry(
            "dlib_face_recognition_resnet_v1",
            "dlib_face_recognition_resnet_model_v1.dat",
            "55533b28a95800a551ba546ba62fe69625c7e95a7061c338adffead08719da30",
            "https://pypi.org/project/face-recognition-models/0.3.0/",
            "CC0-1.0",
            "face-embedding",
            "dlib ResNet face embedding (128-d), as face_recognition uses",
            package="face_recognition_models",
        ),
        ModelEntry(
            "dlib_shape_predictor_5",
            "shape_predictor_5_face_landmarks.dat",
            "c4b1e9804792707d3a405c2c16a80a20269e6675021f64a41d30fffafbc41888",
            "https://pypi.org/project/face-recognition-models/0.3.0/",
            "CC0-1.0",
            "face-embedding",
            "dlib 5-point face landmarks, aligns faces for the embedding",
            package="face_recognition_models",
        ),
        ModelEntry(
            "ultraface_slim_320",
            "version-slim-320.onnx",
            "e9adbd0f920ddcce9368434c4d34d72520dc0c19b526fd44b4ef49bde2c3b1a8",
            "https://github.com/Linzaer/Ultra-Light-Fast-Generic-Face-Detector-1MB/tree/master/models/onnx",
            "MIT",
            "face-detector",
            "Ultra-Light face detector (slim), 320x240",
        ),
        ModelEntry(
            "ultraface_rfb_320",
            "version-RFB-320.onnx",
            "34cd7e60aeff28744c657de7a3dc64e872d506741de66987f3426f2b79f88017",
            "https://github.com/Linzaer/Ultra-Light-Fast-Generic-Face-Detector-1MB/tree/master/models/onnx",
            "MIT",
            "face-detector",
            "Ultra-Light face detector (RFB), 320x240",
        ),
    )
}


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def cache_dir() -> Path:
    return Path(os.environ.get("CARPE_CACHE", Path.home() / ".cache" / "carpe")) / "models"


_PREFERRED: list[Path] = []  # folders searched before all others while `preferring()` is active


@contextmanager
def preferring(folder: str | Path) -> Iterator[None]:
    """Look for model files in `folder` first (a replay's attachments). Every file is still checked against
    its registered sha256, so where a file comes from never changes what it computes."""
    _PREFERRED.insert(0, Path(folder))
    try:
        yield
    finally:
        _PREFERRED.remove(Path(folder))


def named_models_dir() -> Path | None:
    """The folder CARPE_MODELS names (None when unset). One that is not a folder is an error: searching on past it
    would resolve the models from another folder than the one asked for, in silence."""
    value = os.environ.get("CARPE_MODELS")
    if not value:
        return None
    folder = Path(value)
    if not folder.is_dir():
        raise ModelError(
            f"CARPE_MODELS={value}: not a folder; point it at the folder that holds the model files, or unset it"
        )
    return folder


def search_dirs() -> list[Path]:
    """Folders searched for model files, in order (see module docstring)."""
    dirs: list[Path] = list(_PREFERRED)
    named = named_models_dir()
    if named is not None:
        dirs.append(named)
    dirs.append(cache_dir())
    project_root = Path(__file__).resolve().parent.parent
    for base in (project_root, Path.cwd()):
        candidate = base.parent / "shared" / "models"
        if candidate not in dirs:
            dirs.append(candidate)
    return dirs


def entry(name: str) -> ModelEntry:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ModelError(f"unknown model {name!r}; known models: {', '.join(sorted(REGISTRY))}") from None


def find(name: str) -> Path | None:
    """The first existing file for `name` in the search folders (not yet verified), or None."""
    model = entry(name)
    folders = search_dirs()
    if model.package:
        folders.append(_package_models_dir(model.package))
    for folder in folders:
        path = folder / model.filename
        if path.is_file():
            return path
    return None


def _package_models_dir(package: str) -> Path:
    # find_spec locates the package without importing it (face_recognition_models imports the
    # deprecated pkg_resources on import).
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return Path(package) / "models"  # not installed: a path that does not exist
    return Path(next(iter(spec.submodule_search_locations))) / "models"


def verify(name: str, path: Path) -> None:
    model = entry(name)
    actual = sha256_of(path)
    if actual != model.sha256:
        raise ModelError(
            f"model file {path} is corrupted or not the registered {name!r}: sha256 {actual}, expected {model.sha256}"
        )


def resolve(name: str, download: bool = False) -> Path:
    """Path of the verified file for model `name`."""
    model = entry(name)
    path = find(name)
    if path is None:
        if not download:
            looked = ", ".join(str(d) for d in search_dirs())
            raise ModelError(
                f"model {name!r} not found: no file {model.filename} (sha256 {model.sha256}) in {looked}; "
                f"set CARPE_MODELS to a folder that has it, or run `carpe models pull {name}` when online"
            )
        path = pull(name)
    verify(name, path)
    return path


def pull(name: str) -> Path:
    """Download `name` into the cache folder, keeping it only if its sha256 matches."""
    model = entry(name)
    target = cache_dir() / model.filename
    target.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(target, overwrite=True) as part:  # a cache file that failed its check is replaced
        try:
            with urllib.request.urlopen(model.url, timeout=60) as response, open(part, "wb") as handle:
                shutil.copyfileobj(response, handle)
        except OSError as error:
            raise ModelError(f"could not download {name!r} from {model.url}: {error}") from None
        actual = sha256_of(part)
        if actual != model.sha256:
            raise ModelError(f"download of {name!r} from {model.url} has sha256 {actual}, expected {model.sha256}")
    return target
