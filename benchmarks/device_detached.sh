#!/usr/bin/env bash
# Runs benchmarks/device_session.sh in a process session of its own, so that a GPU session
# longer than one device call (at most 10 minutes) goes on across consecutive calls on the
# same warm machine. Each call waits up to WAIT seconds (default 570), then copies what the
# session has written so far to $OUT; the session's own results stay in /tmp/detached.
#   call 1: PART=staged STAGED_LIMIT=900 bash benchmarks/device_detached.sh
#   call 2 (within the machine's idle time): ATTACH=1 bash benchmarks/device_detached.sh
# A call with ATTACH=1 starts nothing. /tmp/detached/done holds the session's exit status.
set -uo pipefail
OUT=${OUT:?set OUT to the device call output folder}
DIR=/tmp/detached
if [ -z "${ATTACH:-}" ]; then
  rm -rf "$DIR" && mkdir -p "$DIR"
  OUT="$DIR" setsid bash -c \
    'bash benchmarks/device_session.sh > "$0/stdout.txt" 2>&1; echo $? > "$0/done"' "$DIR" \
    < /dev/null &
fi
deadline=$(( SECONDS + ${WAIT:-570} ))
while [ ! -f "$DIR/done" ] && [ $SECONDS -lt $deadline ]; do sleep 5; done
cp -r "$DIR"/. "$OUT"/
[ -f "$DIR/done" ] && echo "session ended: rc $(cat "$DIR/done")" || echo "session still running"
tail -n 3 "$DIR/session.log" 2>/dev/null
