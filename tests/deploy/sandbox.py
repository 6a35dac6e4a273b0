"""Run a command under the kernel-level restrictions of a systemd unit, without systemd.

    python tests/deploy/sandbox.py [--no-mdwe] deploy/piezo-ilc.service -- piezo-ilc daemon ...

What the unit's [Service] section says, applied to this process and then ``exec``-ed into
the command (every restriction is inherited across fork and execve):

- ``NoNewPrivileges=yes``: ``PR_SET_NO_NEW_PRIVS``;
- ``CapabilityBoundingSet=`` (empty) and ``AmbientCapabilities=`` (empty): every capability
  dropped from the bounding set and from the effective, permitted and inheritable sets;
- ``MemoryDenyWriteExecute=yes``: the kernel's own ``PR_SET_MDWE`` (refuse writable and
  executable mappings and any gain of execute permission), which systemd's seccomp rules
  approximate and which systemd 257 itself applies where the kernel has it;
- ``SystemCallFilter=`` (an allow list, then ``~`` deny lists), resolved into system calls by
  ``systemd-analyze syscall-filter``, with ``SystemCallErrorNumber=`` as the refusal and
  ``SystemCallArchitectures=native`` (libseccomp's filter admits the native ABI only);
- ``RestrictAddressFamilies=``: ``socket()`` admitted only for the listed families (others
  fail with the same errno as a filtered call; systemd says EAFNOSUPPORT).

Not applied (namespaces and cgroups need systemd or root): the ProtectSystem/PrivateTmp
mounts, PrivateDevices, ProtectProc, IPAddressDeny. A failure to set up any restriction is
an error (exit 125), never a silently weaker sandbox; ``--no-mdwe`` is the one explicit
exception, for kernels before 6.3 (the vcan VM's 6.1).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

PR_CAPBSET_DROP = 24
PR_SET_NO_NEW_PRIVS = 38
PR_SET_MDWE = 65
PR_MDWE_REFUSE_EXEC_GAIN = 1
SCMP_ACT_ALLOW = 0x7FFF0000
SCMP_CMP_EQ = 4
_LINUX_CAPABILITY_VERSION_3 = 0x20080522
EXIT_SETUP_FAILED = 125
ADDRESS_FAMILIES = {"AF_UNIX": 1, "AF_INET": 2, "AF_INET6": 10, "AF_NETLINK": 16,
                    "AF_PACKET": 17, "AF_CAN": 29, "AF_BLUETOOTH": 31}


class SandboxError(RuntimeError):
    """A restriction of the unit cannot be applied here."""


def service_settings(unit: Path) -> dict[str, list[str]]:
    """Every ``Key=value`` of the [Service] section, values of repeated keys in order."""
    settings: dict[str, list[str]] = {}
    section = ""
    for raw in unit.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
        elif section == "[Service]" and "=" in line:
            key, value = line.split("=", 1)
            settings.setdefault(key.strip(), []).append(value.strip())
    return settings


def syscall_groups() -> dict[str, list[str]]:
    """systemd's named groups (``@system-service`` ...) as systemd-analyze lists them."""
    tool = shutil.which("systemd-analyze")
    if tool is None:
        raise SandboxError("systemd-analyze is not installed: cannot resolve syscall groups")
    text = subprocess.run([tool, "syscall-filter"], check=True, capture_output=True,
                          text=True, timeout=60).stdout
    groups: dict[str, list[str]] = {}
    current: list[str] | None = None
    for line in text.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif current is not None and line.startswith("    ") and not line.strip().startswith("#"):
            current.append(line.strip())
        elif not line.strip():
            current = None
    return groups


def _expand(items: Iterable[str], groups: dict[str, list[str]]) -> set[str]:
    names: set[str] = set()
    for item in items:
        if item.startswith("@"):
            if item not in groups:
                raise SandboxError(f"unknown system call group {item}")
            names |= _expand(groups[item], groups)
        else:
            names.add(item)
    return names


def allowed_syscalls(filters: list[str], groups: dict[str, list[str]]) -> set[str]:
    """systemd's reading of repeated SystemCallFilter= lines: the first allow list, minus
    every ``~`` list, plus later allow lists."""
    allowed: set[str] | None = None
    for entry in filters:
        deny = entry.startswith("~")
        names = _expand(entry.lstrip("~").split(), groups)
        if allowed is None:
            if deny:
                raise SandboxError("a deny-only SystemCallFilter= is not supported here")
            allowed = set(names)
        elif deny:
            allowed -= names
        else:
            allowed |= names
    if allowed is None:
        raise SandboxError("the unit has no SystemCallFilter=")
    return allowed


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(None, use_errno=True)


def _prctl(option: int, arg: int, what: str) -> None:
    libc = _libc()
    libc.prctl.argtypes = [ctypes.c_int, ctypes.c_ulong, ctypes.c_ulong, ctypes.c_ulong,
                           ctypes.c_ulong]
    if libc.prctl(option, arg, 0, 0, 0) != 0:
        code = ctypes.get_errno()
        raise SandboxError(f"{what}: {os.strerror(code)}")


def drop_capabilities() -> None:
    last = int(Path("/proc/sys/kernel/cap_last_cap").read_text())
    for cap in range(last + 1):
        _prctl(PR_CAPBSET_DROP, cap, f"dropping capability {cap} from the bounding set")

    class Header(ctypes.Structure):
        _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]

    class Data(ctypes.Structure):
        _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32),
                    ("inheritable", ctypes.c_uint32)]

    header = Header(_LINUX_CAPABILITY_VERSION_3, 0)
    data = (Data * 2)()
    if _libc().capset(ctypes.byref(header), data) != 0:
        raise SandboxError(f"capset: {os.strerror(ctypes.get_errno())}")


class _ArgCmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("datum_a", ctypes.c_uint64),
                ("datum_b", ctypes.c_uint64)]


def install_syscall_filter(allowed: set[str], families: list[int], refusal: int) -> int:
    """Load a seccomp filter: ``allowed`` pass, ``socket`` only for ``families``, every
    other call fails with ``refusal``. Returns how many names this architecture knows."""
    path = ctypes.util.find_library("seccomp")
    if path is None:
        raise SandboxError("libseccomp is not installed")
    seccomp = ctypes.CDLL(path)
    seccomp.seccomp_init.restype = ctypes.c_void_p
    seccomp.seccomp_init.argtypes = [ctypes.c_uint32]
    seccomp.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    seccomp.seccomp_rule_add_array.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int,
                                               ctypes.c_uint, ctypes.POINTER(_ArgCmp)]
    seccomp.seccomp_load.argtypes = [ctypes.c_void_p]
    seccomp.seccomp_release.argtypes = [ctypes.c_void_p]
    ctx = seccomp.seccomp_init(0x00050000 | (refusal & 0xFFFF))  # SCMP_ACT_ERRNO(refusal)
    if not ctx:
        raise SandboxError("seccomp_init failed")
    known = 0
    try:
        for name in sorted(allowed - {"socket"}):
            number = seccomp.seccomp_syscall_resolve_name(name.encode())
            if number < 0:  # not a system call of this architecture (e.g. _time64 forms)
                continue
            known += 1
            if seccomp.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, number, 0, None) != 0:
                raise SandboxError(f"cannot allow system call {name}")
        if "socket" in allowed:
            number = seccomp.seccomp_syscall_resolve_name(b"socket")
            for family in families:
                compare = _ArgCmp(0, SCMP_CMP_EQ, family, 0)
                if seccomp.seccomp_rule_add_array(ctx, SCMP_ACT_ALLOW, number, 1,
                                                  ctypes.byref(compare)) != 0:
                    raise SandboxError(f"cannot allow socket() for family {family}")
        if seccomp.seccomp_load(ctx) != 0:
            raise SandboxError("seccomp_load failed")
    finally:
        seccomp.seccomp_release(ctx)
    return known


def apply_unit(unit: Path, mdwe: bool = True) -> None:
    """Apply the unit's restrictions to this process (see the module docstring)."""
    settings = service_settings(unit)

    def single(key: str) -> str:
        values = settings.get(key, [])
        if len(values) != 1:
            raise SandboxError(f"expected one {key}= line in {unit}, found {len(values)}")
        return values[0]

    if single("NoNewPrivileges") != "yes":
        raise SandboxError("the unit does not set NoNewPrivileges=yes")
    if single("SystemCallArchitectures") != "native":
        raise SandboxError("the unit does not set SystemCallArchitectures=native")
    refusal = getattr(errno, single("SystemCallErrorNumber"))
    families = [ADDRESS_FAMILIES[name] for name in single("RestrictAddressFamilies").split()]
    allowed = allowed_syscalls(settings.get("SystemCallFilter", []), syscall_groups())
    if single("CapabilityBoundingSet") == "" and single("AmbientCapabilities") == "":
        drop_capabilities()
    _prctl(PR_SET_NO_NEW_PRIVS, 1, "PR_SET_NO_NEW_PRIVS")
    if single("MemoryDenyWriteExecute") == "yes" and mdwe:
        _prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, "PR_SET_MDWE (kernel 6.3 or later)")
    install_syscall_filter(allowed, families, refusal)


def main(argv: list[str]) -> int:
    mdwe = argv[:1] != ["--no-mdwe"]
    argv = argv[0 if mdwe else 1 :]
    if len(argv) < 3 or argv[1] != "--":
        print("usage: sandbox.py [--no-mdwe] UNIT -- COMMAND [ARG...]", file=sys.stderr)
        return 2
    try:
        apply_unit(Path(argv[0]), mdwe=mdwe)
    except (SandboxError, OSError, subprocess.SubprocessError) as exc:
        print(f"sandbox: {exc}", file=sys.stderr)
        return EXIT_SETUP_FAILED
    os.execvp(argv[2], argv[2:])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
