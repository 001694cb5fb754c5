"""A policy file's metadata and observation layout, read without torch.

A policy file (:mod:`policies.export`) is a ``torch.jit.save`` archive: a zip whose
``<name>/extra/`` folder holds ``layout.json`` and ``metadata.json``. Everything an agent checks
before it runs a file (the format, the wire form, the layout against the world's, which shipped
file fits the world) is in those two entries, so it is read here with :mod:`zipfile` alone: an
agent on the ONNX Runtime path (:mod:`policies.inference`) never imports torch.
:func:`policies.export.load_policy` applies the same checks to a file it loads with torch.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim_world.obs_layout import ObservationLayout

POLICY_FORMAT = "scalecomm-policy/3"
"""3: any method (its wire form), memory state in and out, flat observations, robot ids.
2: the SCALE-COMM network alone, four observation arrays."""
EXTRA_FILES = ("layout.json", "metadata.json")
DEFAULT_POLICY_DIR = Path(__file__).resolve().parent / "default_policy"
"""Where the shipped policy files are."""
DEFAULT_POLICY = DEFAULT_POLICY_DIR / "scalecomm_small.pt"
"""The shipped policy of the default world (``small``); agents pick theirs by layout with
:func:`find_policy_file`."""
WIRE_FORMS = ("none", "unit", "token", "bits")
"""Every wire form a policy file may name (:mod:`policies.methods.base` says what each sends)."""


class PolicyFileError(ValueError):
    """A policy file is missing, unreadable, corrupt or lacks its metadata."""


class PolicyLayoutError(PolicyFileError):
    """A policy file was trained for another observation layout than the world's."""


@dataclass
class PolicyFile:
    """A checked policy file's layout and metadata (no model: see :mod:`policies.inference`)."""

    layout: ObservationLayout
    """The observation layout it was trained for."""
    metadata: dict
    """``metadata.json``: method, wire, message_dim, memory, state_dim, codebook, ..."""
    path: Path
    """Where it is."""

    @property
    def wire(self) -> str:
        """The file's wire form (:data:`WIRE_FORMS`)."""
        return self.metadata["wire"]

    @property
    def token_mode(self) -> bool:
        """True for a file whose wire sends only prototype ids."""
        return self.wire == "token"

    @property
    def state_dim(self) -> int:
        """Memory state size per robot (0 without memory)."""
        return int(self.metadata["state_dim"])

    @property
    def recurrent(self) -> bool:
        """True when the policy carries a memory state from step to step."""
        return self.metadata.get("memory", "none") != "none"

    @property
    def codebook_array(self) -> np.ndarray:
        """The codebook (P, d) float32 a token receiver looks prototype ids up in."""
        rows = self.metadata["codebook"]
        return np.asarray(rows, dtype=np.float32).reshape(len(rows), -1)


def checked_policy_file(path: Path, files: dict[str, str]) -> PolicyFile:
    """The :class:`PolicyFile` of ``path`` from its extra files' texts, or PolicyFileError /
    PolicyLayoutError in one line."""
    try:
        layout_dict = json.loads(files["layout.json"])
        metadata = json.loads(files["metadata.json"])
    except (ValueError, TypeError) as err:
        raise PolicyFileError(f"{path}: policy metadata missing or corrupt ({err})") from err
    if not isinstance(layout_dict, dict) or metadata.get("format") != POLICY_FORMAT:
        found = metadata.get("format") if isinstance(metadata, dict) else None
        raise PolicyFileError(
            f"{path}: policy file format {found!r}, this code reads "
            f"{POLICY_FORMAT!r}; re-export it from its checkpoint (scalecomm export --ckpt)"
        )
    if metadata.get("wire") not in WIRE_FORMS:
        raise PolicyFileError(f"{path}: policy metadata names no known wire form")
    try:
        layout = ObservationLayout.from_dict(layout_dict)
    except (ValueError, TypeError) as err:
        raise PolicyLayoutError(
            f"{path}: its observation layout "
            f"{layout_dict.get('version')!r} is unreadable here ({err})"
        ) from None
    return PolicyFile(layout, metadata, path)


def read_policy_file(
    path: str | Path | None = None, expected_layout: ObservationLayout | dict | None = None
) -> PolicyFile:
    """Read a policy file's metadata (default: the shipped one) and check it against the
    world's layout, without torch.

    Raises:
        PolicyFileError: the file is missing, not a policy archive, or lacks its metadata.
        PolicyLayoutError: its layout differs from ``expected_layout`` (message lists what).
    """
    path = Path(path) if path is not None else DEFAULT_POLICY
    if not path.is_file():
        raise PolicyFileError(f"{path}: no such policy file")
    files = {name: "" for name in EXTRA_FILES}
    try:
        with zipfile.ZipFile(path) as archive:
            for entry in archive.namelist():
                folder, _, name = entry.rpartition("/")
                if name in files and folder.endswith("extra"):
                    files[name] = archive.read(entry).decode("utf-8")
    except (OSError, zipfile.BadZipFile, UnicodeDecodeError) as err:
        raise PolicyFileError(
            f"{path}: not a readable TorchScript policy file ({type(err).__name__}: {err})"
        ) from err
    policy = checked_policy_file(path, files)
    if expected_layout is not None:
        check_layout(policy, expected_layout)
    return policy


def check_layout(policy: PolicyFile, expected: ObservationLayout | dict) -> None:
    """PolicyLayoutError naming every difference if ``policy`` was trained for another layout."""
    world = (
        expected
        if isinstance(expected, ObservationLayout)
        else ObservationLayout.from_dict(expected)
    )
    diff = world.differences(policy.layout.to_dict())
    if diff:
        raise PolicyLayoutError(
            f"{policy.path} was trained for another observation layout: " + "; ".join(diff)
        )


def find_policy_file(
    layout: ObservationLayout | dict,
    layout_name: str = "",
    folder: str | Path = DEFAULT_POLICY_DIR,
) -> PolicyFile:
    """The shipped policy file (``folder/*.pt``) whose stored observation layout equals the
    world's; files are tried in name order, so the choice is the same on every robot.

    ``layout_name`` (the world's layout preset, e.g. ``large``) only makes the error say which
    training command would produce a fitting file. Unreadable files are skipped (and named in
    the error when nothing fits).

    Raises:
        PolicyLayoutError: no file fits; the message lists what is there and what to do next.
    """
    world = layout if isinstance(layout, ObservationLayout) else ObservationLayout.from_dict(layout)
    folder = Path(folder)
    seen = []
    for path in sorted(folder.glob("*.pt")):
        try:
            policy = read_policy_file(path)
        except PolicyFileError as err:
            seen.append(f"{path.name} (unreadable: {err})")
            continue
        if not world.differences(policy.layout.to_dict()):
            return policy
        width, height = policy.layout.width, policy.layout.height
        seen.append(f"{path.name} ({policy.layout.version}, {width:g} x {height:g} m floor)")
    name = layout_name or "LAYOUT"
    raise PolicyLayoutError(
        f"no policy in {folder} fits the running world's observation layout "
        f"({world.version}, {world.width:g} x {world.height:g} m floor, K={world.num_candidates}"
        f"{f', layout {layout_name!r}' if layout_name else ''}); there: "
        f"{', '.join(seen) or 'nothing'}. Pass --policy FILE, or train and export one: "
        f"scalecomm train --env warehouse --layout {name} --out runs/train/{name} && scalecomm "
        f"export --ckpt runs/train/{name}/checkpoint.pt --out {folder}/scalecomm_{name}.pt "
        f"(or, to try the stack untrained: scalecomm export --untrained --layout {name} "
        "--out FILE)"
    )


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes (hex): what a converted copy records of its source."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
