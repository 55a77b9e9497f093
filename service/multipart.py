"""``multipart/form-data`` parsed in memory from a body already read whole.

Starlette's ``request.form()`` spools every file part into a ``SpooledTemporaryFile`` that rolls over to
disk past 1 MB (a float32 640 x 480 depth TIFF is 1.2 MB) and then writes and reads it through the
thread pool, one hand-off per chunk: that was a few milliseconds per request of the HTTP path. Bodies
here are bounded (``max_body_bytes``, checked as they arrive), so the parts can stay in memory: one pass
of python-multipart's parser (the same parser Starlette uses) over the bytes, with Starlette's limits and
its error messages (a malformed body is 400 ``bad_request``).
"""

from __future__ import annotations

import codecs
from dataclasses import dataclass, field

from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.errors import BadRequest


@dataclass
class Part:
    """One part: ``filename`` is ``None`` for a plain field (then ``value`` is its text)."""

    name: str
    filename: str | None
    data: bytes
    #: a plain field's text in the form's charset (latin-1 where it does not decode, as Starlette)
    value: str = ""


@dataclass
class _Current:
    disposition: bytes = b""
    header_name: bytes = b""
    header_value: bytes = b""
    chunks: list[bytes] = field(default_factory=list)
    size: int = 0
    name: str = ""
    filename: str | None = None


def _decode(value: bytes, charset: str) -> str:
    try:
        return value.decode(charset)
    except (UnicodeDecodeError, LookupError):
        return value.decode("latin-1")


def parse_form(
    body: bytes, content_type: str, *, max_files: int, max_fields: int, max_part_size: int
) -> dict[str, Part]:
    """Parts by name (the last one wins for a repeated name, as Starlette's ``FormData.get``).

    ``max_files``/``max_fields``: most file parts / plain fields; ``max_part_size``: largest plain field,
    in bytes (file parts are bounded by the body limit). Raises :class:`BadRequest` for anything malformed.
    """
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise BadRequest("Missing boundary in multipart.")
    charset = params.get(b"charset", b"utf-8")
    try:
        cs = codecs.lookup(charset.decode("latin-1") if isinstance(charset, bytes) else charset).name
    except LookupError:
        cs = "latin-1"
    parts: dict[str, Part] = {}
    cur = _Current()
    counts = {"files": 0, "fields": 0}

    def on_part_begin() -> None:
        nonlocal cur
        cur = _Current()

    def on_header_field(data: bytes, start: int, end: int) -> None:
        cur.header_name += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        cur.header_value += data[start:end]

    def on_header_end() -> None:
        if cur.header_name.lower() == b"content-disposition":
            cur.disposition = cur.header_value
        cur.header_name = cur.header_value = b""

    def on_headers_finished() -> None:
        _, options = parse_options_header(cur.disposition)
        if b"name" not in options:
            raise BadRequest('The Content-Disposition header field "name" must be provided.')
        cur.name = _decode(options[b"name"], cs)
        if b"filename" in options:
            cur.filename = _decode(options[b"filename"], cs)
            counts["files"] += 1
            if counts["files"] > max_files:
                raise BadRequest(f"Too many files. Maximum number of files is {max_files}.")
        else:
            counts["fields"] += 1
            if counts["fields"] > max_fields:
                raise BadRequest(f"Too many fields. Maximum number of fields is {max_fields}.")

    def on_part_data(data: bytes, start: int, end: int) -> None:
        cur.size += end - start
        if cur.filename is None and cur.size > max_part_size:
            raise BadRequest(f"Part exceeded maximum size of {max_part_size // 1024}KB.")
        cur.chunks.append(data[start:end])

    def on_part_end() -> None:
        data = cur.chunks[0] if len(cur.chunks) == 1 else b"".join(cur.chunks)
        value = _decode(data, cs) if cur.filename is None else ""
        parts[cur.name] = Part(cur.name, cur.filename, data, value)

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
        },
    )
    try:
        parser.write(body)
        parser.finalize()
    except FormParserError:
        raise BadRequest("Invalid multipart data.") from None
    return parts
