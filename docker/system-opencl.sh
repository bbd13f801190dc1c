#!/bin/sh
# A system OpenCL beside the one pip brings: Debian's pocl-opencl-icd (PoCL 3.1, LLVM 15).
#
# pip's pyopencl[pocl] bundles PoCL 3.0-rc2 with LLVM 14, which cannot compile a single kernel for a
# CPU newer than LLVM 14 knows (AMD Zen 5: "unknown target CPU 'generic'") and whose x86 back end aborts
# on some kernels when it targets AVX-512 (AMD Zen 4).  flatcloud picks the newest LLVM that works
# (server/sim/opencl.py) and says what it chose in `flatcloud doctor`.
#
# Used by `make` (first set-up), .ci/run and docker/Dockerfile.server.  It installs only where it can:
# as root, with apt-get, and when no system PoCL is registered yet.  Elsewhere it says what to add.
# Exit status 0 always: without a system PoCL flatcloud still runs where pip's PoCL compiles.
set -u
if command -v dpkg-query >/dev/null 2>&1; then
    # Debian keeps /etc/OpenCL/vendors/pocl.icd after a removal (a conffile): ask dpkg
    if dpkg-query -W -f='${Status}' pocl-opencl-icd 2>/dev/null | grep -q "install ok installed"; then
        exit 0
    fi
elif [ -e /etc/OpenCL/vendors/pocl.icd ]; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    export DEBIAN_FRONTEND=noninteractive
    if apt-get install -y -q --no-install-recommends pocl-opencl-icd >/dev/null 2>&1 \
       || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q --no-install-recommends pocl-opencl-icd >/dev/null 2>&1; }; then
        echo "installed Debian's pocl-opencl-icd (a system OpenCL beside pip's PoCL)"
        exit 0
    fi
    echo "note: could not install pocl-opencl-icd with apt-get; flatcloud uses pip's PoCL (see flatcloud doctor)"
    exit 0
fi
echo "note: no system PoCL; flatcloud uses pip's PoCL 3.0 (LLVM 14). On CPUs newer than LLVM 14 knows (AMD Zen 5)" \
     "it cannot compile: install pocl-opencl-icd (Debian/Ubuntu: sudo apt-get install pocl-opencl-icd). flatcloud doctor tells."
exit 0
