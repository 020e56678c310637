"""ROS 2 bags as input: rosbag2 directories, and which profile an input's output gets.

``ros2 bag record -s mcap`` writes a directory: ``metadata.yaml`` plus one or more
``<name>_<i>.mcap`` files (more when the bag was split by size or duration). This module
opens such a directory as one input, file after file, with
:class:`~spherefast_service.mcap_input.McapImageReader` on each, and says whether an
input is a ROS 2 recording (:func:`input_profile`), so that ``process`` writes a ROS 2 bag
for a ROS 2 input and a protobuf (Foxglove) file for anything else.

``metadata.yaml`` is rosbag2's ``BagMetadata`` (rosbag2_storage/bag_metadata.hpp) under
the key ``rosbag2_bagfile_information``: ``storage_identifier`` (``mcap`` or ``sqlite3``)
and ``relative_file_paths`` (the files, in order, relative to the directory) are what is
read here. A directory without ``metadata.yaml`` (a copied-out or unfinished bag) is read
as its ``*.mcap`` files in name order. sqlite3 bags are refused with the rosbag2 command
that converts them.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.summary import Summary
from ruamel.yaml import YAML, YAMLError

from .mcap_input import (
    ImageMessage,
    ImageTopic,
    McapImageReader,
    McapInputError,
    RawMessage,
    ReadReport,
    summary_image_topics,
)
from .recorder import PROFILE_FOXGLOVE, PROFILE_ROS2

METADATA = "metadata.yaml"
_ROS2_SCHEMAS = ("ros2msg", "ros2idl")


def bag_files(path: str | os.PathLike[str]) -> list[str]:
    """The MCAP files of an input: ``[path]`` for a file, the bag's files for a directory.

    Raises:
        McapInputError: a directory that is not an MCAP bag (sqlite3 storage, a
            ``metadata.yaml`` that does not parse, no ``.mcap`` files).

    Example:
        >>> bag_files("recordings/fisheye_ros2.mcap")
        ['recordings/fisheye_ros2.mcap']
    """
    folder = Path(path)
    if not folder.is_dir():
        return [os.fspath(path)]
    meta = folder / METADATA
    if not meta.exists():
        files = sorted(folder.glob("*.mcap"))
        if not files:
            raise McapInputError(f"{folder} has neither {METADATA} nor .mcap files")
        return [os.fspath(f) for f in files]
    try:
        info = YAML(typ="safe").load(meta.read_text(encoding="utf-8"))
        info = info["rosbag2_bagfile_information"]
        storage = str(info.get("storage_identifier", ""))
        relative = [str(p) for p in info["relative_file_paths"]]
    except (OSError, YAMLError, KeyError, TypeError, AttributeError) as exc:
        raise McapInputError(f"{meta} is not a rosbag2 metadata file: {exc}") from exc
    if storage != "mcap":
        raise McapInputError(
            f"{folder} is a {storage or 'non-MCAP'} bag; convert it with "
            f"'ros2 bag convert' to MCAP storage first"
        )
    if not relative:
        raise McapInputError(f"{meta} lists no files")
    return [os.fspath(folder / p) for p in relative]


def _summary(path: str | os.PathLike[str]) -> Summary | None:
    try:
        with open(path, "rb") as fh:
            return make_reader(fh).get_summary()
    except (OSError, McapError, ValueError, EOFError, IndexError, struct.error):
        return None  # no footer or a damaged summary: decided from the header alone


def input_profile(path: str | os.PathLike[str]) -> str:
    """``"ros2"`` if the input is a ROS 2 recording, else ``"foxglove"``.

    A ROS 2 recording is a rosbag2 directory, an MCAP whose header profile is ``ros2``,
    or one whose channels (from its summary) are all CDR with ROS 2 schemas. An input
    that cannot be read is ``"foxglove"`` (the reader reports why it cannot be read).

    Example:
        >>> input_profile("recordings/fisheye_ros2.mcap")
        'ros2'
    """
    if Path(path).is_dir():
        return PROFILE_ROS2
    try:
        with open(path, "rb") as fh:
            if make_reader(fh).get_header().profile == "ros2":
                return PROFILE_ROS2
    except (OSError, McapError, ValueError, EOFError, struct.error):
        return PROFILE_FOXGLOVE
    summary = _summary(path)
    if summary is None or not summary.channels:
        return PROFILE_FOXGLOVE
    schemas = summary.schemas
    cdr = all(
        ch.message_encoding == "cdr"
        and ch.schema_id in schemas
        and schemas[ch.schema_id].encoding in _ROS2_SCHEMAS
        for ch in summary.channels.values()
    )
    return PROFILE_ROS2 if cdr else PROFILE_FOXGLOVE


def image_topics(path: str | os.PathLike[str]) -> list[ImageTopic] | None:
    """:func:`~spherefast_service.mcap_input.summary_image_topics` over every file of a bag.

    Counts are summed per topic; None if a file has no readable summary.
    """
    merged: dict[str, ImageTopic] = {}
    for file in bag_files(path):
        topics = summary_image_topics(file)
        if topics is None:
            return None
        for t in topics:
            have = merged.get(t.topic)
            if have is not None:
                counts = (have.message_count, t.message_count)
                total = None if None in counts else sum(c or 0 for c in counts)
                t = ImageTopic(t.topic, t.schema_name, t.message_encoding, total)
            merged[t.topic] = t
    return sorted(merged.values(), key=lambda t: t.topic)


class BagReader:
    """:class:`~spherefast_service.mcap_input.McapImageReader` over every file of an input.

    Iterating yields each file's messages in turn; a damaged file is read as far as it
    goes and reading goes on with the next. :attr:`report` adds up the files' reports
    (damaged chunks and an early end are named with the file they are in).

    Raises:
        McapInputError: from the constructor, for a missing or unreadable input.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        topics: Iterable[str] | None = None,
        include_raw: bool = False,
    ) -> None:
        self.path = os.fspath(path)
        self._readers = [
            McapImageReader(f, topics=topics, include_raw=include_raw) for f in bag_files(path)
        ]
        self.report = ReadReport()

    def __iter__(self) -> Iterator[ImageMessage | RawMessage]:
        self.report = ReadReport(complete=True)
        many = len(self._readers) > 1
        for reader in self._readers:
            try:
                yield from reader
            finally:
                self._merge(reader, many)

    def _merge(self, reader: McapImageReader, named: bool) -> None:
        got, total = reader.report, self.report
        where = f"{os.path.basename(reader.path)} " if named else ""
        total.messages += got.messages
        total.skipped_chunks += [where + s for s in got.skipped_chunks]
        for topic, schema in got.topics_found.items():
            total.topics_found.setdefault(topic, schema)
        if not got.complete and total.complete:
            total.complete = False
            total.stopped_at = got.stopped_at
            total.error = f"{where}{got.error}" if named else got.error
