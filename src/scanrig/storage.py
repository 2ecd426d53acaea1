"""Where scans are read and rigs written: local paths or fsspec URLs (s3://, gs://,
az://, file://, ...), so that batch workers that share no disk read their inputs and
write their outputs themselves.

A name is a local path or a URL. Writes are atomic either way: a local file is written
beside its target and renamed; an object store makes an object visible only once its
upload is complete. Credentials come the usual way for each store (for S3 the AWS_*
environment variables or ~/.aws; an S3-compatible server through AWS_ENDPOINT_URL).
"""
from __future__ import annotations

import contextlib
import glob
import tempfile
from collections.abc import Iterator
from pathlib import Path, PurePosixPath

from .errors import ScanError


@contextlib.contextmanager
def reaching(name: str):
    """A store's own errors (botocore's: no credentials, no connection, access denied)
    as an OSError with one line that names `name`, as a disk's would be."""
    try:
        yield
    except (ScanError, OSError):
        raise
    except Exception as error:
        reason = (str(error).splitlines() or [""])[0] or type(error).__name__
        raise OSError(f"{name}: {reason}") from None


def is_url(name: str) -> bool:
    return "://" in str(name)


def filesystem(name: str):
    """(fsspec filesystem, its path for `name`). Raises ScanError when the protocol is
    unknown or its package is not installed."""
    import fsspec

    try:
        return fsspec.core.url_to_fs(str(name))
    except ImportError as error:  # fsspec names the package: "Install s3fs to access S3"
        raise ScanError(f"{str(name).split('://')[0]}:// needs a package that is not installed ({error})") from None
    except ValueError as error:
        raise ScanError(f"cannot read {name} ({error})") from None


def is_local(name: str) -> bool:
    from fsspec.implementations.local import LocalFileSystem

    return not is_url(name) or isinstance(filesystem(name)[0], LocalFileSystem)


def local_path(name: str) -> Path:
    """The path of a local name (a plain path or a file:// URL)."""
    return Path(filesystem(name)[1]) if is_url(name) else Path(name)


def join(folder: str, relative) -> str:
    """`folder`/`relative` for a path or a URL ('s3://b/out' + 'a/x' -> 's3://b/out/a/x')."""
    if not is_url(folder):
        return str(Path(folder) / relative)
    return f"{str(folder).rstrip('/')}/{PurePosixPath(relative)}"


def parent(name: str) -> str:
    """The folder a file is in, as a path or a URL."""
    return str(Path(name).parent) if not is_url(name) else str(name).rstrip("/").rsplit("/", 1)[0]


def stem(name: str) -> str:
    return PurePosixPath(str(name)).stem if is_url(name) else Path(name).stem


def find(pattern: str) -> tuple[list[tuple[str, PurePosixPath]], str]:
    """The files a name stands for, each with its path relative to what was named.
    Returns ([(name, relative)], kind): kind 'file' (one file, its own name), 'folder'
    (every file under it), 'glob' (the files matching), or 'missing' (none)."""
    fs, path = filesystem(pattern)
    with reaching(pattern):
        return _find(fs, path, (lambda p: p) if not is_url(pattern) else fs.unstrip_protocol)


def _find(fs, path, rename):
    if fs.isdir(path):
        root = PurePosixPath(path)
        return [(rename(p), PurePosixPath(p).relative_to(root)) for p in sorted(fs.find(path))], "folder"
    if fs.isfile(path):
        return [(rename(path), PurePosixPath(PurePosixPath(path).name))], "file"
    if glob.has_magic(path):
        matches = fs.glob(path, detail=True)
        files = sorted(p for p, info in matches.items() if info.get("type") == "file")
        return [(rename(p), PurePosixPath(PurePosixPath(p).name)) for p in files], "glob"
    return [], "missing"


def listing(folder: str) -> set[str]:
    """Every file under `folder` as a name `join` would give (one listing, however many
    files: a million finished scans are one paged request on an object store)."""
    fs, path = filesystem(folder)
    with reaching(folder):
        fs.invalidate_cache(path)
        if not fs.exists(path):
            return set()
        root = PurePosixPath(path)
        return {join(folder, PurePosixPath(p).relative_to(root)) for p in fs.find(path)}


@contextlib.contextmanager
def _scratch(path: str) -> Iterator[Path]:
    """A path in a temp folder under `path`'s own file name, the folder deleted after."""
    with tempfile.TemporaryDirectory(prefix="scanrig-") as folder:
        yield Path(folder) / PurePosixPath(path).name


@contextlib.contextmanager
def local_copy(name: str, limits=None) -> Iterator[Path]:
    """A local path holding the file `name` (downloaded to a temp folder under its own
    file name, and deleted after, when it is not local already), with the files it
    refers to beside it (io.named_files: an OBJ's .mtl and textures, a .gltf's buffers
    and images, an FBX's textures; those missing are left for the reader to name). A file over
    `limits.max_bytes` (a limits.ScanLimits) is refused before it is downloaded."""
    if is_local(name):
        yield local_path(name)
        return
    from .io import named_files

    fs, path = filesystem(name)
    with _scratch(path) as local:
        with reaching(name):
            fs.invalidate_cache(path)  # a listing this process made earlier is no proof of absence
            if not fs.exists(path):
                raise ScanError("file not found")
            if limits is not None:
                limits.check_bytes(fs.size(path))
            fs.get_file(path, str(local))
            folder, remote = local.parent.resolve(), PurePosixPath(path).parent

            def fetch(relative):  # never from outside the scan's folder
                target = (local.parent / relative).resolve()
                source = str(remote / relative)
                if PurePosixPath(relative).is_absolute() or folder not in target.parents or not fs.exists(source):
                    return None
                if limits is not None:
                    limits.check_bytes(fs.size(source))
                target.parent.mkdir(parents=True, exist_ok=True)
                fs.get_file(source, str(target))
                return target

            named_files(local, fetch)  # those missing are the reader's to report
        yield local


@contextlib.contextmanager
def writer(name: str) -> Iterator[Path]:
    """A local path to write `name`'s content to; on success it becomes `name`: the
    path itself when local (writers there are atomic), else uploaded."""
    if is_local(name):
        yield local_path(name)
        return
    fs, path = filesystem(name)
    with _scratch(path) as local:
        yield local
        with reaching(name):
            fs.put_file(str(local), path)


def remove(name: str) -> None:
    """Remove `name` if it exists, and the temp files a killed local writer left beside
    it (io.atomic_write's names)."""
    if is_local(name):
        path = local_path(name)
        path.unlink(missing_ok=True)
        for temp in path.parent.glob(f".{glob.escape(path.name)}.*.tmp"):
            temp.unlink(missing_ok=True)
        return
    fs, path = filesystem(name)
    with reaching(name), contextlib.suppress(FileNotFoundError):
        fs.rm_file(path)


def append_text(name: str, text: str) -> None:
    """Add `text` at the end of the file `name` (created when missing). An object store
    has no append: the object is read, extended and written again."""
    if is_local(name):
        path = local_path(name)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as file:
            file.write(text)
        return
    fs, path = filesystem(name)
    with reaching(name):
        fs.invalidate_cache(path)
        old = fs.cat_file(path).decode() if fs.exists(path) else ""
        fs.pipe_file(path, (old + text).encode())
