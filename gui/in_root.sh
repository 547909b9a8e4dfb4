#!/usr/bin/env bash
# Runs INSIDE the GUI-test root (started by run_gui_test.sh): a virtual X screen, the extension
# installed as a user installs it, then Blender's real window driven by driver.py.
# Usage: in_root.sh RUN_DIR EXTENSION_ZIP MODULE ENGINE_PYTHON SAMPLE [SUBJECT]
# ENGINE_PYTHON "" sets no preference: the engine runs on Blender's Python with the wheels the
# extension carries.
set -euo pipefail
RUN=$1 ZIP=$2 MODULE=$3 ENGINE_PY=$4 SAMPLE=$5 SUBJECT=${6:-}
OUT=$RUN/out
export HOME=$RUN/home
mkdir -p "$OUT" "$HOME"
log() { echo "gui-test [$(date +%T)]: $*" >&2; }

# 1920x1200: tall enough that the sidebar shows the Fit panel down to its progress bar.
# -displayfd lets Xvfb pick a free display: X's abstract sockets are shared with the host (and any
# other run), so a fixed :99 could collide.
Xvfb -displayfd 3 -screen 0 1920x1200x24 -nolisten tcp -noreset 3>"$OUT/display" >"$OUT/xvfb.log" 2>&1 &
XVFB=$!
BLENDER_PID=
cleanup() {
    [ -n "$BLENDER_PID" ] && kill "$BLENDER_PID" 2>/dev/null || true
    kill "$XVFB" 2>/dev/null || true
    wait 2>/dev/null || true
}
trap cleanup EXIT
for _ in $(seq 100); do [ -s "$OUT/display" ] && break; sleep 0.1; done
DISPLAY=:$(head -n1 "$OUT/display" | tr -d ' \n')
export DISPLAY
for _ in $(seq 50); do xdpyinfo >/dev/null 2>&1 && break; sleep 0.1; done
xdpyinfo >/dev/null 2>&1 || { log "Xvfb did not start"; cat "$OUT/xvfb.log" >&2; exit 1; }
log "Xvfb on $DISPLAY"
glxinfo -B >"$OUT/glxinfo.txt" 2>&1 || true
log "$(grep -E 'renderer string|core profile version' "$OUT/glxinfo.txt" | tr -s ' ' | paste -sd';')"

log "blender $(blender --version 2>/dev/null | head -n1)"
log "installing $ZIP into user_default (as a user does, without --factory-startup)"
blender --command extension install-file -r user_default -e "$ZIP" >"$OUT/install.log" 2>&1 \
    || { cat "$OUT/install.log" >&2; log "extension install failed"; exit 1; }
tail -n 3 "$OUT/install.log" >&2
# A first start shows the "Quick Setup" splash over the window; a user dismisses it once. Saving
# the preferences with the splash off does the same (and keeps the extension enabled).
blender -b --python-expr 'import bpy; bpy.context.preferences.view.show_splash = False; bpy.ops.wm.save_userpref()' \
    >>"$OUT/install.log" 2>&1

ARGS=(--out "$OUT" --sample "$SAMPLE" --module "$MODULE")
[ -n "$ENGINE_PY" ] && ARGS+=(--engine-python "$ENGINE_PY")
[ -n "$SUBJECT" ] && ARGS+=(--subject "$SUBJECT")
log "starting Blender's window with the driver"
# Tags Blender and so every engine it starts (the add-on passes its environment on): /proc here is
# the host's, where other engine processes may run that are none of ours.
TAG=hpso-gui-$$-$(date +%s%N)
HPSO_GUI_TAG=$TAG timeout 1200 blender -noaudio --window-geometry 0 0 1920 1200 --python "$RUN/driver.py" -- \
    "${ARGS[@]}" >"$OUT/blender.log" 2>&1 &
BLENDER_PID=$!
set +e
wait "$BLENDER_PID"
RC=$?
set -e
BLENDER_PID=
log "Blender exited with $RC"
echo "$RC" >"$OUT/blender_rc"
# The headless pipeline as a user with only the installed extension runs it (no checkout).
log "blender --command hpso_fit on the sample"
CLI_ARGS=("$SAMPLE" --jsonl "$OUT/cli.jsonl" --bvh "$OUT/cli.bvh")
[ -n "$SUBJECT" ] && CLI_ARGS+=(--subject "$SUBJECT")
[ -n "$ENGINE_PY" ] && CLI_ARGS+=(--engine-python "$ENGINE_PY")
set +e
timeout 600 blender --command hpso_fit "${CLI_ARGS[@]}" >"$OUT/cli.log" 2>&1
echo "$?" >"$OUT/cli_rc"
set -e
log "hpso_fit exited with $(cat "$OUT/cli_rc")"
log "checking for engine processes left behind, reading the screenshots (OCR)"
# Engine processes still alive after Blender quit (there must be none).
sleep 1
for env in /proc/[0-9]*/environ; do
    if tr '\0' '\n' 2>/dev/null <"$env" | grep -qx "HPSO_GUI_TAG=$TAG"; then
        pid=${env#/proc/}; pid=${pid%/environ}
        echo "$pid $(tr '\0' ' ' 2>/dev/null <"/proc/$pid/cmdline")"
    fi
done >"$OUT/leftover_after_quit.txt"
# OCR of the status bar and the sidebar in each screenshot (rectangles from the driver): is the
# progress really drawn in the window?  Tesseract reads small UI text better enlarged.
for png in "$OUT"/*.png; do
    [ -e "$png" ] || continue
    base=${png%.png}
    convert "$png" -format '%[fx:standard_deviation]' info: >"$base.stddev" 2>/dev/null || true
    case $base in *running*|*before_esc*|*cancelled*|*calibrat*) ;; *) continue ;; esac  # judged
    [ -e "$base.crops" ] || continue
    while read -r label geom; do
        # Light text on Blender's dark theme: enlarge and invert; the white-on-blue of a progress
        # bar reads only after a threshold, which in turn loses the status bar's grey text. Page
        # segmentation misses lines now and then, differently per mode. So: both images, two
        # modes each, all the text kept.
        : >"$base.$label.ocr.txt"
        for pre in "" "-threshold 50%"; do
            # shellcheck disable=SC2086  # $pre is two words or none
            convert "$png" -crop "$geom" +repage -resize 300% -colorspace Gray -negate $pre \
                "$base.$label.tif" 2>/dev/null || continue
            for psm in 6 11; do
                OMP_THREAD_LIMIT=1 tesseract "$base.$label.tif" - --psm "$psm" 2>/dev/null \
                    >>"$base.$label.ocr.txt" || true
            done
        done
        rm -f "$base.$label.tif"
    done <"$base.crops"
done
log "done"
exit 0
