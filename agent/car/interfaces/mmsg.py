"""recvmmsg(2) through ctypes: many datagrams, their receive stamps and the socket's drop
count from one system call.

Why: the live radar path reads a CAN_RAW socket one frame per ``recvmsg``, a system call
and a Python loop turn a frame (a tuple, a list of control messages parsed in Python). On
a saturated bus that is 8,000 turns a second on the receive thread, which competes for the
GIL with the front end; under the test VM's emulated CPU it was the larger share of a
core. Here one call fills preallocated buffers with up to ``n`` frames and their control
messages, and the stamps and drop counts are read from them as arrays.

Linux only (recvmmsg is Linux's; glibc and musl export it). ``MultiRecv.available()``
says whether it can be used; the caller keeps its recvmsg loop for the rest.

Layout: struct mmsghdr is a struct msghdr and an unsigned int, laid out by ctypes for this
ABI. The control messages come in the order the kernel writes them for a CAN_RAW socket
(sock_recv_cmsgs: the timestamp, then SO_RXQ_OVFL): where every frame's first control
message is the SO_TIMESTAMPNS one (what the kernel does), the stamps are read at fixed
offsets for all frames at once; otherwise each frame's control messages are walked.
"""

from __future__ import annotations

import ctypes
import errno
import os
import socket
import struct

import numpy as np

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
SO_RXQ_OVFL = getattr(socket, "SO_RXQ_OVFL", 40)
MSG_DONTWAIT = socket.MSG_DONTWAIT
_TIMESPEC = 16  # struct timespec on LP64
_CMSG_HDR = ctypes.sizeof(ctypes.c_size_t) + 8  # cmsg_len, cmsg_level, cmsg_type
_ALIGN = ctypes.sizeof(ctypes.c_size_t)


def _cmsg_align(n: int) -> int:
    return (n + _ALIGN - 1) & ~(_ALIGN - 1)


class _IoVec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _MsgHdr(ctypes.Structure):
    _fields_ = [
        ("msg_name", ctypes.c_void_p),
        ("msg_namelen", ctypes.c_uint32),
        ("msg_iov", ctypes.c_void_p),
        ("msg_iovlen", ctypes.c_size_t),
        ("msg_control", ctypes.c_void_p),
        ("msg_controllen", ctypes.c_size_t),
        ("msg_flags", ctypes.c_int),
    ]


class _MMsgHdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _MsgHdr), ("msg_len", ctypes.c_uint)]


def _libc_recvmmsg():
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _libc_recvmmsg()
# control space per frame: a timespec and a 32-bit counter, each with its header
CONTROL_BYTES = _cmsg_align(_CMSG_HDR + _TIMESPEC) + _cmsg_align(_CMSG_HDR + 4)
_OFF_TS_TYPE = ctypes.sizeof(ctypes.c_size_t) + 4
_OFF_OVFL = _cmsg_align(_CMSG_HDR + _TIMESPEC)


class MultiRecv:
    """Reads up to ``n`` datagrams of ``size`` bytes from ``fd`` per call."""

    @staticmethod
    def available() -> bool:
        return _RECVMMSG is not None and os.environ.get("PARKAGENT_RECVMMSG", "1") != "0"

    def __init__(self, fd: int, n: int, size: int):
        if _RECVMMSG is None:
            raise OSError(errno.ENOSYS, "recvmmsg is not available")
        self.fd, self.n, self.size = fd, n, size
        self.data = np.zeros((n, size), np.uint8)
        self.control = np.zeros((n, CONTROL_BYTES), np.uint8)
        self._iov = (_IoVec * n)()
        self._msgs = (_MMsgHdr * n)()
        d0, c0 = self.data.ctypes.data, self.control.ctypes.data
        for i in range(n):
            self._iov[i].iov_base = d0 + i * size
            self._iov[i].iov_len = size
            h = self._msgs[i].msg_hdr
            h.msg_iov = ctypes.addressof(self._iov[i])
            h.msg_iovlen = 1
            h.msg_control = c0 + i * CONTROL_BYTES
        # the fields the kernel rewrites (controllen, flags, len) as arrays over the structs
        view = np.frombuffer(self._msgs, dtype=np.dtype(_MMsgHdr))
        self._controllen = view["msg_hdr"]["msg_controllen"]
        self._flags = view["msg_hdr"]["msg_flags"]
        self._len = view["msg_len"]

    def recv(self, limit: int) -> tuple[int, np.ndarray, np.ndarray, int | None]:
        """Without waiting: (count, lengths (count,), stamps (count, 2) int64 seconds and
        nanoseconds or -1 where a frame had none, the largest SO_RXQ_OVFL total seen or
        None). The frames are in ``self.data[:count]``. Raises OSError as recvmmsg does,
        but returns 0 for EAGAIN."""
        k = max(0, min(limit, self.n))
        if k == 0:
            return 0, np.zeros(0, np.int64), np.zeros((0, 2), np.int64), None
        self._controllen[:k] = CONTROL_BYTES
        self._flags[:k] = 0
        got = _RECVMMSG(self.fd, ctypes.addressof(self._msgs), k, MSG_DONTWAIT, None)
        if got < 0:
            e = ctypes.get_errno()
            if e in (errno.EAGAIN, errno.EWOULDBLOCK):
                return 0, np.zeros(0, np.int64), np.zeros((0, 2), np.int64), None
            raise OSError(e, os.strerror(e))
        lengths = self._len[:got].astype(np.int64)
        ctl = self.control[:got]
        clen = self._controllen[:got]
        stamps = np.full((got, 2), -1, np.int64)
        ovfl = None
        ts_first = (
            (clen >= _CMSG_HDR + _TIMESPEC)
            & (ctl[:, 8 : 8 + 4].view(np.int32)[:, 0] == socket.SOL_SOCKET)
            & (ctl[:, _OFF_TS_TYPE : _OFF_TS_TYPE + 4].view(np.int32)[:, 0] == SO_TIMESTAMPNS)
        )
        if ts_first.all():
            stamps[:] = ctl[:, _CMSG_HDR : _CMSG_HDR + _TIMESPEC].view(np.int64)
            has_ovfl = (clen >= _OFF_OVFL + _CMSG_HDR + 4) & (
                ctl[:, _OFF_OVFL + _OFF_TS_TYPE : _OFF_OVFL + _OFF_TS_TYPE + 4].view(np.int32)[:, 0]
                == SO_RXQ_OVFL
            )
            if has_ovfl.any():
                at = _OFF_OVFL + _CMSG_HDR
                ovfl = int(ctl[has_ovfl, at : at + 4].view(np.uint32).max())
        else:
            for i in range(got):
                ts, ov = _walk(bytes(ctl[i, : int(clen[i])]))
                if ts is not None:
                    stamps[i] = ts
                if ov is not None:
                    ovfl = ov if ovfl is None else max(ovfl, ov)
        return got, lengths, stamps, ovfl


def _walk(buf: bytes) -> tuple[tuple[int, int] | None, int | None]:
    """One frame's control messages, walked one by one: (stamp, drop count)."""
    ts = ov = None
    off = 0
    hdr = struct.Struct("@Nii")
    while off + hdr.size <= len(buf):
        length, level, kind = hdr.unpack_from(buf, off)
        if length < hdr.size:
            break
        data = buf[off + _CMSG_HDR : off + length]
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= _TIMESPEC:
            ts = struct.unpack_from("@qq", data)
        elif level == socket.SOL_SOCKET and kind == SO_RXQ_OVFL and len(data) >= 4:
            ov = struct.unpack_from("@I", data)[0]
        off += _cmsg_align(length)
    return ts, ov
