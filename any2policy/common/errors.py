"""User-facing errors.

Every error a user can cause with bad input is an :class:`Any2PolicyError`. The CLI prints it as one
line (no traceback) and exits non-zero. Conversion errors name the file, the topic/feature and the
timestamp, so a user can find the offending message in Foxglove or `ros2 bag info`.
"""

from __future__ import annotations


def one_line(text: str, limit: int = 400) -> str:
    """A library's message as one line of at most `limit` characters (some span lines: a message
    definition rosbags could not parse)."""
    flat = " ".join(str(text).split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


class Any2PolicyError(Exception):
    """Base class: an error caused by the user's input or configuration, printed as one line."""

    exit_code = 2


class ConfigError(Any2PolicyError):
    """A config/recipe key is missing or has a bad value. Name the key and the file."""


def format_time_ns(t_ns: int) -> str:
    """Seconds with all nine decimals, by integer division (a float loses ns at epoch times).

    >>> format_time_ns(1_700_000_000_000_000_005)
    '1700000000.000000005 s'
    """
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(int(t_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d} s"


class DataError(Any2PolicyError):
    """Bad recording content: names file, topic (stream) and timestamp where known.

    >>> str(DataError("image size changed from 640x480 to 320x240", file="a.mcap", topic="/cam", t_ns=1_500_000_000))
    'a.mcap: /cam @ 1.500000000 s: image size changed from 640x480 to 320x240'
    """

    def __init__(self, message: str, *, file: str | None = None, topic: str | None = None,
                 t_ns: int | None = None):
        self.message, self.file, self.topic, self.t_ns = message, file, topic, t_ns
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = []
        if self.file:
            where.append(str(self.file))
        if self.topic:
            where.append(self.topic + (f" @ {format_time_ns(self.t_ns)}" if self.t_ns is not None else ""))
        elif self.t_ns is not None:
            where.append(f"@ {format_time_ns(self.t_ns)}")
        return ": ".join(where + [self.message])

    def at(self, *, file: str | None = None, topic: str | None = None, t_ns: int | None = None) -> DataError:
        """Fill in location fields that the raiser did not know (the caller often knows the file)."""
        self.file = self.file or file
        self.topic = self.topic or topic
        self.t_ns = self.t_ns if self.t_ns is not None else t_ns
        self.args = (self.__str__(),)
        return self


class TruncatedRecording(DataError):
    """The recording is damaged (cut short, bytes changed): readers raise it after the readable messages.

    The message says where (``damaged at byte N``), why, and the last intact message's time; ``t_ns``
    is that time and ``offset`` the damaged byte (None when unknown). Printed as ``file: message``: the
    time is in the message, not in front of it (it is where the good part ends, not where a message
    was bad).
    """

    def __init__(self, message: str, *, file: str | None = None, topic: str | None = None,
                 t_ns: int | None = None, offset: int | None = None):
        self.offset = offset
        super().__init__(message, file=file, topic=topic, t_ns=t_ns)

    def __str__(self) -> str:
        where = [str(x) for x in (self.file, self.topic) if x]
        return ": ".join([*where, self.message])


class MissingCheckpoint(ConfigError):
    """A model/encoder checkpoint path does not exist; never triggers a download."""
