"""Registry of the model weights a backend can use, where omgs looks for them, and ``omgs weights [fetch NAME]``.

Where: one weights folder, ``--weights-dir`` if given, else env ``OMGS_WEIGHTS_DIR``, else the config's
``weights_dir`` (default ``~/.cache/omgs/weights``). Relative weight paths in the config resolve against it.

Nothing in omgs downloads at run time; ``omgs weights fetch NAME`` is the one place that does, for a user with
internet. A download goes to ``FILE.part`` with HTTP Range resume (run the command again after a cut), is checked,
and only then renamed atomically to ``FILE``; a failed check deletes the ``.part`` and leaves no file.

Integrity policy (only hashes that come from a public source):

- ``hub``: Hugging Face files. The hub publishes the sha256 of every LFS file (the weights) in the ``X-Linked-Etag``
  header of its ``resolve`` URL; that sha256 is checked. Small non-LFS files (configs, tokenizers) have only their git
  blob sha1 in the ``ETag`` header; that git-blob hash is checked instead.
- ``prefix``: torchvision checkpoints carry the first 8 hex digits of their sha256 in the file name (torch.hub's
  convention); that prefix is checked. ``--sha256`` gives a full check.
- ``user``: no public hash is known to omgs (MASt3R from NAVER LABS, the LPIPS linear layers from GitHub). The fetch
  needs ``--sha256 HEX``, or ``--no-verify``, which downloads and prints the file's sha256 marked unverified.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

Verify = Literal["hub", "prefix", "user"]


def resolve_weights_dir(explicit: str | None = None) -> Path:
    """``explicit`` (``--weights-dir``), else env ``OMGS_WEIGHTS_DIR``, else the config default ``weights_dir``."""
    if explicit:
        return Path(explicit).expanduser()
    env = os.environ.get("OMGS_WEIGHTS_DIR")
    if env:
        return Path(env).expanduser()
    from .config import OmgsConfig

    return OmgsConfig().weights_root()


@dataclass(frozen=True)
class WeightFile:
    """One file of a model. ``alternatives`` are other accepted names (e.g. ``pytorch_model.bin``), tried in order
    when fetching if the first is not on the server."""

    name: str
    url: str
    verify: Verify
    sha256_prefix: str | None = None
    alternatives: tuple[str, ...] = ()


@dataclass(frozen=True)
class ModelEntry:
    name: str
    role: str
    description: str
    licence: str
    commercial_use: bool
    source: str
    folder: str | None  # sub-folder of the weights folder (Hugging Face model folders); None: files at top level
    files: tuple[WeightFile, ...]
    config_hint: str
    notes: str = ""

    def path(self, weights_dir: Path) -> Path:
        return weights_dir / self.folder if self.folder else weights_dir / self.files[0].name

    def missing(self, weights_dir: Path) -> list[str]:
        base = weights_dir / self.folder if self.folder else weights_dir
        return [f.name for f in self.files
                if not any((base / n).is_file() for n in (f.name, *f.alternatives))]


_HF = "https://huggingface.co"


def _hf_files(repo: str, names: list[str]) -> tuple[WeightFile, ...]:
    out = []
    for n in names:
        alts = ("pytorch_model.bin",) if n == "model.safetensors" else ()
        out.append(WeightFile(n, f"{_HF}/{repo}/resolve/main/{n}", "hub", alternatives=alts))
    return tuple(out)


_SAM_FILES = ["config.json", "preprocessor_config.json", "model.safetensors"]
_CLIP_FILES = ["config.json", "preprocessor_config.json", "tokenizer.json", "tokenizer_config.json", "vocab.json",
               "merges.txt", "special_tokens_map.json", "model.safetensors"]
_SIGLIP_FILES = ["config.json", "preprocessor_config.json", "tokenizer_config.json", "special_tokens_map.json",
                 "spiece.model", "model.safetensors"]
MAST3R_FILE = "MASt3R_ViTLarge_BaseDecoder_512_catmlpdpt_metric.pth"

REGISTRY: dict[str, ModelEntry] = {e.name: e for e in [
    ModelEntry("mast3r", "geometry (paper tracking path)", "MASt3R ViT-Large, base decoder, 512, metric",
               "CC BY-NC-SA 4.0", False, "https://github.com/naver/mast3r", None,
               (WeightFile(MAST3R_FILE, f"https://download.europe.naverlabs.com/ComputerVision/MASt3R/{MAST3R_FILE}",
                           "user"),),
               f"tracking.frontend=mast3r tracking.mast3r.checkpoint={MAST3R_FILE}",
               "non-commercial use only"),
    ModelEntry("sam-vit-base", "masks", "Segment Anything ViT-B (transformers folder)", "Apache-2.0", True,
               f"{_HF}/facebook/sam-vit-base", "sam-vit-base", _hf_files("facebook/sam-vit-base", _SAM_FILES),
               "semantics.segmenter=sam semantics.sam_path=sam-vit-base"),
    ModelEntry("sam-vit-huge", "masks", "Segment Anything ViT-H (transformers folder; the paper's model)",
               "Apache-2.0", True, f"{_HF}/facebook/sam-vit-huge", "sam-vit-huge",
               _hf_files("facebook/sam-vit-huge", _SAM_FILES),
               "semantics.segmenter=sam semantics.sam_path=sam-vit-huge"),
    ModelEntry("clip-vit-b16", "image-text", "OpenAI CLIP ViT-B/16 (transformers folder)", "MIT", True,
               f"{_HF}/openai/clip-vit-base-patch16", "clip-vit-base-patch16",
               _hf_files("openai/clip-vit-base-patch16", _CLIP_FILES),
               "semantics.encoder=clip semantics.encoder_path=clip-vit-base-patch16"),
    ModelEntry("siglip-b16", "image-text", "SigLIP base patch16 224 (transformers folder)", "Apache-2.0", True,
               f"{_HF}/google/siglip-base-patch16-224", "siglip-base-patch16-224",
               _hf_files("google/siglip-base-patch16-224", _SIGLIP_FILES),
               "semantics.encoder=siglip semantics.encoder_path=siglip-base-patch16-224"),
    ModelEntry("lpips-alex-backbone", "metric (LPIPS)", "torchvision ImageNet AlexNet (LPIPS backbone)",
               "BSD-3-Clause (torchvision)", True, "https://pytorch.org/vision/stable/models.html", None,
               (WeightFile("alexnet-owt-7be5be79.pth", "https://download.pytorch.org/models/alexnet-owt-7be5be79.pth",
                           "prefix", sha256_prefix="7be5be79"),),
               "omgs eval --renders ... (looked for in the weights folder)"),
    ModelEntry("lpips-alex", "metric (LPIPS)", "LPIPS v0.1 linear layers for AlexNet", "BSD-2-Clause", True,
               "https://github.com/richzhang/PerceptualSimilarity", None,
               (WeightFile("lpips_alex_v0.1.pth",
                           "https://github.com/richzhang/PerceptualSimilarity/raw/master/lpips/weights/v0.1/alex.pth",
                           "user"),),
               "omgs eval --renders ... (needs lpips-alex-backbone too)"),
]}


def status(weights_dir: Path) -> list[dict]:
    """One row per registry entry: what it is, where omgs looks, licence, present or not."""
    rows = []
    for e in REGISTRY.values():
        missing = e.missing(weights_dir)
        rows.append({"name": e.name, "role": e.role, "description": e.description, "path": str(e.path(weights_dir)),
                     "present": not missing, "missing": missing, "licence": e.licence,
                     "commercial_use": e.commercial_use, "source": e.source, "config": e.config_hint,
                     "files": [{"name": f.name, "url": f.url, "verify": f.verify} for f in e.files],
                     "notes": e.notes})
    return rows


# -------------------------------------------------------------------------------------------------------- fetching


class FetchError(RuntimeError):
    """A download that could not complete (network, server, or a failed integrity check)."""


@dataclass
class Expected:
    """What a downloaded file is checked against: ``kind`` sha256 (full or prefix) or git-blob sha1."""

    kind: Literal["sha256", "sha256-prefix", "git-sha1", "none"]
    value: str = ""
    source: str = ""

    def check(self, path: Path) -> str:
        """-> the file's sha256; raises FetchError on mismatch."""
        sha256 = hashlib.sha256()
        sha1 = hashlib.sha1()
        size = path.stat().st_size
        sha1.update(b"blob %d\0" % size)
        with open(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                sha256.update(chunk)
                sha1.update(chunk)
        got = sha256.hexdigest()
        ok = {"sha256": got == self.value, "sha256-prefix": got.startswith(self.value),
              "git-sha1": sha1.hexdigest() == self.value, "none": True}[self.kind]
        if not ok:
            actual = sha1.hexdigest() if self.kind == "git-sha1" else got
            raise FetchError(f"{path.name}: {self.kind} mismatch (expected {self.value} from {self.source}, "
                             f"got {actual}); the partial download was deleted")
        return got


_HEX64 = re.compile(r"^[0-9a-f]{64}$")
_HEX40 = re.compile(r"^[0-9a-f]{40}$")


def _etag(value: str | None) -> str:
    return (value or "").strip().removeprefix("W/").strip('"').lower()


def hub_expected(client, url: str) -> Expected:
    """The Hugging Face hub's published hash of ``url``: LFS sha256 (``X-Linked-Etag``) or git-blob sha1 (``ETag``)."""
    import httpx

    try:
        r = client.head(url, follow_redirects=False)
    except httpx.HTTPError as exc:
        raise FetchError(f"cannot reach {url}: {exc}") from None
    if r.status_code == 404:
        raise FileNotFoundError(f"{url}: not on the server (404)")
    if r.status_code >= 400:
        raise FetchError(f"{url}: HTTP {r.status_code}")
    linked = _etag(r.headers.get("x-linked-etag"))
    if _HEX64.match(linked):
        return Expected("sha256", linked, "the hub's X-Linked-Etag")
    plain = _etag(r.headers.get("etag"))
    if _HEX40.match(plain):
        return Expected("git-sha1", plain, "the hub's ETag (git blob)")
    if _HEX64.match(plain):
        return Expected("sha256", plain, "the hub's ETag")
    raise FetchError(f"{url}: the server published no usable hash (X-Linked-Etag / ETag); pass --sha256")


def download(client, url: str, dest: Path, expected: Expected) -> str:
    """Resumable download of ``url`` to ``dest`` via ``dest.part`` (HTTP Range), checked, then atomically renamed.

    Returns the sha256 of the file. A network cut leaves the ``.part`` for the next call to resume from.
    """
    import httpx

    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    offset = part.stat().st_size if part.is_file() else 0
    headers = {"Range": f"bytes={offset}-"} if offset else {}
    try:
        with client.stream("GET", url, headers=headers, follow_redirects=True) as r:
            if r.status_code == 416 and offset:  # nothing left to send: the .part is complete
                pass
            elif r.status_code == 404:
                raise FileNotFoundError(f"{url}: not on the server (404)")
            elif r.status_code not in (200, 206):
                raise FetchError(f"{url}: HTTP {r.status_code}")
            else:
                mode = "ab" if (r.status_code == 206 and offset) else "wb"  # 200: the server ignored Range
                with open(part, mode) as fh:
                    for data in r.iter_bytes():  # as received, so a cut loses nothing already read
                        fh.write(data)
    except httpx.HTTPError as exc:
        have = part.stat().st_size if part.is_file() else 0
        raise FetchError(f"download of {url} interrupted after {have} bytes ({exc}); run the same command again "
                         f"to resume from {part}") from None
    try:
        sha = expected.check(part)
    except FetchError:
        part.unlink(missing_ok=True)
        raise
    os.replace(part, dest)
    return sha


def fetch_model(name: str, weights_dir: Path, *, url: str | None = None, sha256: str | None = None,
                no_verify: bool = False, client=None, log=print) -> list[Path]:
    """Fetch every missing file of registry entry ``name`` into ``weights_dir``.

    ``url`` overrides the source: the file's URL for a one-file entry, a base URL (``{url}/{file}``) otherwise.
    ``sha256`` overrides the expected hash (one-file entries only).
    """
    import httpx

    if name not in REGISTRY:
        raise ValueError(f"unknown model {name!r}; known: {', '.join(REGISTRY)}")
    entry = REGISTRY[name]
    if sha256 is not None:
        sha256 = sha256.strip().lower()
        if not _HEX64.match(sha256):
            raise ValueError(f"--sha256 must be 64 hex digits, got {sha256!r}")
        if len(entry.files) > 1:
            raise ValueError(f"{name} has {len(entry.files)} files; --sha256 applies to one-file models only")
    base = weights_dir / entry.folder if entry.folder else weights_dir
    own_client = client is None
    client = client or httpx.Client(timeout=httpx.Timeout(30.0, read=120.0))
    done = []
    try:
        for f in entry.files:
            existing = next((base / n for n in (f.name, *f.alternatives) if (base / n).is_file()), None)
            if existing is not None:
                log(f"{existing}: present")
                done.append(existing)
                continue
            last_missing: Exception | None = None
            for fname in (f.name, *f.alternatives):
                src = f.url.rsplit("/", 1)[0] + "/" + fname
                if url:
                    src = url if len(entry.files) == 1 else url.rstrip("/") + "/" + fname
                try:
                    expected = _expected_for(client, f, src, sha256, no_verify)
                    log(f"fetching {src} -> {base / fname} (check: {expected.kind} from {expected.source})")
                    got = download(client, src, base / fname, expected)
                except FileNotFoundError as exc:
                    last_missing = exc
                    continue
                if expected.kind == "none":
                    log(f"{base / fname}: UNVERIFIED download, sha256 {got}")
                else:
                    log(f"{base / fname}: ok, sha256 {got}")
                done.append(base / fname)
                break
            else:
                raise FetchError(f"{name}: no source has {f.name} ({last_missing})")
    finally:
        if own_client:
            client.close()
    return done


def _expected_for(client, f: WeightFile, src: str, sha256: str | None, no_verify: bool) -> Expected:
    if sha256:
        return Expected("sha256", sha256, "--sha256")
    if f.verify == "hub":
        return hub_expected(client, src)
    if f.verify == "prefix" and f.sha256_prefix:
        return Expected("sha256-prefix", f.sha256_prefix, "the file name (torch.hub convention)")
    if no_verify:
        return Expected("none", "", "nothing (--no-verify)")
    raise ValueError(f"no public sha256 is known for {f.name}; pass --sha256 HEX (from a source you trust) "
                     "or --no-verify to download unchecked and see its hash")
