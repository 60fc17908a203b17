"""CLOCK_MONOTONIC timerfds with absolute deadlines, through ``os`` (3.13+) or ctypes.

``timerfd_create`` / ``timerfd_settime`` with ``TFD_TIMER_ABSTIME``: the kernel counts every
expiration, so a reader knows exactly how many deadlines passed while it was busy (missed
ticks are counted, never absorbed). Python 3.11 and 3.12 have no ``os.timerfd_*``, hence
the libc calls. Import-light (ctypes, os): the control loop's process imports it.
"""

from __future__ import annotations

import ctypes
import errno
import os
import sys
import time

__all__ = ["timerfd_api", "timerfd_available"]

_NS_PER_S = 1_000_000_000


_CLOCK_MONOTONIC = 1  # <time.h>; equals time.CLOCK_MONOTONIC on Linux
_TFD_TIMER_ABSTIME = 1  # <sys/timerfd.h>
_TFD_NONBLOCK = os.O_NONBLOCK  # TFD_* flags alias the O_* flags on Linux
_TFD_CLOEXEC = getattr(os, "O_CLOEXEC", 0o2000000)


class _Timespec(ctypes.Structure):
    # time_t and long are both the native long on the Linux ABIs we run on (x86_64, aarch64).
    _fields_ = (("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long))


class _Itimerspec(ctypes.Structure):
    _fields_ = (("it_interval", _Timespec), ("it_value", _Timespec))


def _timespec(ns: int) -> _Timespec:
    sec, nsec = divmod(ns, _NS_PER_S)
    return _Timespec(sec, nsec)


class _TimerFdApi:
    """``timerfd_create`` / ``timerfd_settime`` through ``os`` (3.13+) or ``ctypes`` (libc)."""

    def __init__(self) -> None:
        self._native = hasattr(os, "timerfd_create") and hasattr(os, "timerfd_settime_ns")
        self._libc: ctypes.CDLL | None = None
        if not self._native:
            if not sys.platform.startswith("linux"):
                raise OSError(errno.ENOSYS, "timerfd is Linux-only")
            libc = ctypes.CDLL(None, use_errno=True)
            create, settime = libc.timerfd_create, libc.timerfd_settime  # AttributeError: none
            create.argtypes = (ctypes.c_int, ctypes.c_int)
            create.restype = ctypes.c_int
            settime.argtypes = (
                ctypes.c_int,
                ctypes.c_int,
                ctypes.POINTER(_Itimerspec),
                ctypes.POINTER(_Itimerspec),
            )
            settime.restype = ctypes.c_int
            self._libc = libc

    def create(self, *, nonblocking: bool) -> int:
        """A new CLOCK_MONOTONIC timerfd (close-on-exec; non-blocking if asked)."""
        if self._native:
            flags = os.TFD_CLOEXEC | (os.TFD_NONBLOCK if nonblocking else 0)
            return os.timerfd_create(time.CLOCK_MONOTONIC, flags=flags)
        assert self._libc is not None
        flags = _TFD_CLOEXEC | (_TFD_NONBLOCK if nonblocking else 0)
        fd = self._libc.timerfd_create(_CLOCK_MONOTONIC, flags)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create: {os.strerror(err)}")
        return fd

    def arm_absolute(self, fd: int, first_ns: int, interval_ns: int) -> None:
        """First expiry at monotonic ``first_ns``, then every ``interval_ns`` (0: disarm)."""
        if self._native:
            os.timerfd_settime_ns(
                fd, flags=os.TFD_TIMER_ABSTIME, initial=first_ns, interval=interval_ns
            )
            return
        assert self._libc is not None
        spec = _Itimerspec(_timespec(interval_ns), _timespec(first_ns))
        if self._libc.timerfd_settime(fd, _TFD_TIMER_ABSTIME, ctypes.byref(spec), None) < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime: {os.strerror(err)}")


_api: _TimerFdApi | None = None
_api_error: BaseException | None = None


def timerfd_api() -> _TimerFdApi:
    """The process-wide timerfd accessor; raises OSError if timerfd cannot be used here."""
    global _api, _api_error
    if _api is None and _api_error is None:
        try:
            api = _TimerFdApi()
            os.close(api.create(nonblocking=True))  # probe: seccomp/containers may refuse it
            _api = api
        except (OSError, AttributeError) as exc:
            _api_error = exc
    if _api is None:
        raise OSError(errno.ENOSYS, f"timerfd unavailable: {_api_error}")
    return _api


def timerfd_available() -> bool:
    """True if a CLOCK_MONOTONIC timerfd can be created in this process."""
    try:
        timerfd_api()
    except OSError:
        return False
    return True
