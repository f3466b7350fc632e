"""The image's requirements from pyproject.toml: the dependencies, [cluster] and the extras
named in argv[1] (comma-separated; an extra that names others, as envs = pgservice[...],
brings theirs). One per line on stdout, for `pip install -r`."""

import re
import sys

import tomllib

project = tomllib.load(open("pyproject.toml", "rb"))["project"]
extras = project["optional-dependencies"]
todo = ["cluster", *[e.strip() for e in (sys.argv[1] if len(sys.argv) > 1 else "").split(",") if e.strip()]]
seen, reqs = set(), list(project["dependencies"])
while todo:
    extra = todo.pop()
    if extra in seen:
        continue
    if extra not in extras:
        sys.exit(f"requirements.py: pyproject.toml has no extra {extra!r} (has: {', '.join(sorted(extras))})")
    seen.add(extra)
    for req in extras[extra]:
        own = re.fullmatch(r"pgservice\[(.*)\]", req)
        if own:
            todo += own.group(1).split(",")
        else:
            reqs.append(req)
print("\n".join(dict.fromkeys(reqs)))
