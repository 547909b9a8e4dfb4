# Sourced by build_root.sh and run_gui_test.sh: mount and unmount the kernel file systems a chroot
# needs. Every mount is recorded so that unmount_root undoes exactly what mount_root did, in
# reverse order, even when the caller is interrupted (callers install it as an EXIT trap).
HPSO_MOUNTED=()

mount_root() {
    local root=$1 target
    for spec in "proc:proc" "sys:sys" "dev:dev" "dev/pts:dev/pts"; do
        target=$root/${spec#*:}
        mkdir -p "$target"
        if mountpoint -q "$target"; then
            continue  # already mounted by a previous run that could not clean up; reuse it
        fi
        case ${spec%%:*} in
            proc) mount -t proc proc "$target" ;;
            *) mount --bind "/${spec%%:*}" "$target" ;;
        esac
        HPSO_MOUNTED+=("$target")
    done
    # Debian's mount tools and some installers read /etc/mtab; in a chroot it must follow /proc.
    ln -sfn /proc/self/mounts "$root/etc/mtab"
    # Name resolution for apt and pip inside the root.
    cp -L /etc/resolv.conf "$root/etc/resolv.conf" 2>/dev/null || true
}

unmount_root() {
    local root=$1 i target
    for ((i = ${#HPSO_MOUNTED[@]} - 1; i >= 0; i--)); do
        target=${HPSO_MOUNTED[$i]}
        umount "$target" 2>/dev/null || umount -l "$target" 2>/dev/null || true
    done
    HPSO_MOUNTED=()
    # Also catch anything left under the root by an earlier, killed run (deepest first).
    if command -v findmnt >/dev/null; then
        { findmnt -rn -o TARGET | grep -F "$root/" || true; } | sort -r | while read -r target; do
            umount "$target" 2>/dev/null || umount -l "$target" 2>/dev/null || true
        done
    fi
}

assert_unmounted() {
    local root=$1
    if findmnt -rn -o TARGET | grep -qF "$root/"; then
        echo "gui: file systems still mounted under $root:" >&2
        findmnt -rn -o TARGET | grep -F "$root/" >&2
        return 1
    fi
}

# Run a command inside the root with a clean environment: nothing of the host's (pip settings,
# proxies' variables, the caller's PYTHONPATH) leaks into the programs under test.
in_root() {
    local root=$1; shift
    chroot "$root" /usr/bin/env -i PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
        HOME=/root LANG=C.UTF-8 TERM=dumb "$@"
}
