"""Counts what one scanned control step costs in the compiled program.

Reads the optimised HLO of a compiled rollout, finds the ``while`` loop with
the rollout's trip count and counts, in its body, the instructions that launch
work (fusions, library calls, copies, ...) and the arithmetic inside them. On a
GPU every such top-level instruction is (at least) one kernel per step.

  python benchmarks/hlo_stats.py --batch 256 --dtype float32
"""

import argparse
import collections
import re

# Top-level instructions that launch no kernel.
_FREE = {"parameter", "get-tuple-element", "tuple", "bitcast", "constant",
         "after-all", "partition-id", "replica-id"}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%?([\w.\-]+) = (.+?) ([a-z][\w\-]*)\(")
_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")


def split_computations(hlo: str) -> dict[str, list[str]]:
  comps, name = {}, None
  for line in hlo.splitlines():
    header = _HEADER.match(line)
    if header and not line.startswith(" "):
      name = header.group(1)
      comps[name] = []
    elif name is not None and line.strip() and line.strip() != "}":
      comps[name].append(line)
  return comps


def _opcode(line: str):
  match = _INSTRUCTION.match(line)
  return match.group(3) if match else None


def _called(line: str) -> list[str]:
  names = re.findall(r"(?:calls|body|condition|to_apply|branch_computations)=\{?%?([\w.\-, %]+)\}?", line)
  out = []
  for group in names:
    out.extend(n.strip().lstrip("%") for n in group.split(","))
  return out


def _arith(comps, name, seen=None) -> collections.Counter:
  """Opcodes inside a computation and everything it calls (fused computations)."""
  seen = set() if seen is None else seen
  counts = collections.Counter()
  if name in seen or name not in comps:
    return counts
  seen.add(name)
  for line in comps[name]:
    op = _opcode(line)
    if op:
      counts[op] += 1
    for callee in _called(line):
      counts += _arith(comps, callee, seen)
  return counts


def step_stats(hlo: str, trip_count: int) -> dict:
  """Kernel-launching instructions and arithmetic of the loop body with ``trip_count``."""
  comps = split_computations(hlo)
  body = None
  for lines in comps.values():
    for line in lines:
      if " while(" in line and f'"n":"{trip_count}"' in line:
        body = re.search(r"body=%?([\w.\-]+)", line).group(1)
  if body is None:
    # Fall back to the largest while body.
    bodies = [re.search(r"body=%?([\w.\-]+)", l).group(1)
              for lines in comps.values() for l in lines if " while(" in l]
    if not bodies:
      return dict(found=False)
    body = max(bodies, key=lambda b: len(comps.get(b, [])))
  launches = collections.Counter()
  for line in comps[body]:
    op = _opcode(line)
    if op and op not in _FREE:
      launches[op] += 1
  arith = _arith(comps, body)
  flops = sum(arith[k] for k in ("add", "subtract", "multiply", "divide", "negate",
                                 "maximum", "minimum", "abs", "select", "compare"))
  return dict(found=True, body=body, launches=sum(launches.values()),
              launch_kinds=dict(launches.most_common()),
              elementwise_ops=flops,
              transcendentals=sum(arith[k] for k in ("sine", "cosine", "rsqrt",
                                                     "sqrt", "tanh", "exponential")),
              hlo_chars=len(hlo))


def main():
  import jax  # pylint: disable=import-outside-toplevel
  import common  # pylint: disable=import-outside-toplevel
  parser = argparse.ArgumentParser(description=__doc__)
  parser.add_argument("--batch", type=int, default=256)
  parser.add_argument("--dtype", default="float32")
  parser.add_argument("--dump", help="write the optimised HLO to this file")
  args = parser.parse_args()
  common.enable_x64_if_needed([args.dtype])
  config = common.paper_config()
  inputs = common.paper_batch(args.batch, args.dtype)
  compiled, _, compile_s = common.compile_timed(common.batched_rollout(config), *inputs)
  hlo = compiled.as_text()
  if args.dump:
    open(args.dump, "w").write(hlo)
  stats = step_stats(hlo, config.num_steps)
  print(jax.devices()[0].device_kind, args.dtype, f"compile {compile_s:.1f} s", stats)


if __name__ == "__main__":
  main()
