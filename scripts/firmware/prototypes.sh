#!/usr/bin/env bash
# Turn an Arduino sketch (.ino) into C++ the way the Arduino IDE does: declare every
# top-level function before the first definition (a .ino may call a function above
# its definition; C++ may not). Usage: prototypes.sh SKETCH.ino > SKETCH.cpp
set -euo pipefail
ino="$1"
# A top-level function definition: at column 0, a return type, a name, a parameter
# list, optionally the opening brace and a comment; no control keywords.
def='^[A-Za-z_][A-Za-z0-9_<>]*[ *]+[A-Za-z_][A-Za-z0-9_]*[ ]*\(.*\)[ ]*\{?[ ]*(//.*)?$'
first=$(grep -nE "$def" "$ino" | grep -vE '^[0-9]+:(if|else|while|for|switch|return)\b' | head -1 | cut -d: -f1)
if [ -z "$first" ]; then
  echo "prototypes.sh: no function definition found in $ino" >&2
  exit 1
fi
echo "// Generated from $ino by scripts/firmware/prototypes.sh: the sketch with its"
echo "// functions declared before use (what the Arduino IDE does). Do not edit."
echo "#line 1 \"$ino\""
head -n $((first - 1)) "$ino"
echo "// --- generated prototypes ---"
grep -E "$def" "$ino" | grep -vE '^(if|else|while|for|switch|return)\b' \
  | sed -E 's#//.*$##; s#[ ]*\{?[ ]*$##; s#$#;#'
echo "#line $first \"$ino\""
tail -n +"$first" "$ino"
