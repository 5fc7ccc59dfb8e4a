"""Follow the config through the main command: every call into an advrl function that takes the
run's config (the typed `Config`, the composed `DictConfig`) or what carries it (`AttackSetup`,
`PhysicalPatchAttack`) as an argument, by the file it lives in. Prints the path, the moves
between files and how often the path enters advrl/tasks/attack.py.

    python benchmarks/trace_config_path.py [run_dir]     (a 1-iteration attack into run_dir)
"""

from __future__ import annotations

import os
import sys
import tempfile

ROOT = os.path.join(os.getcwd(), "advrl")
CARRIERS = ("Config", "AttackSetup", "PhysicalPatchAttack")


def main() -> None:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    run_dir = sys.argv[1] if len(sys.argv) > 1 else tempfile.mkdtemp(prefix="advrl_trace_")
    print("command:", " ".join([os.path.basename(sys.executable), *sys.argv]))
    path: list[tuple[str, str]] = []

    def carries_config(frame) -> bool:
        code = frame.f_code
        for name in code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]:
            value = frame.f_locals.get(name)
            kind = type(value).__name__
            if name != "self" and (kind in CARRIERS or (kind == "DictConfig" and "task" in value)):
                return True
        return False

    def profile(frame, event, arg):
        if event == "call" and frame.f_code.co_filename.startswith(ROOT) and carries_config(frame):
            where = os.path.relpath(frame.f_code.co_filename, os.getcwd())
            if not path or path[-1][0] != where:
                path.append((where, frame.f_code.co_name))

    from advrl.run import cli

    sys.argv = ["advrl.run", "+experiment=straight", "attack.iterations=1", "eval.random_patches=1",
                f"hydra.run.dir={run_dir}"]
    sys.setprofile(profile)
    try:
        cli()
    except SystemExit:
        pass
    finally:
        sys.setprofile(None)
    files = [f for f, _ in path]
    print("path:", " -> ".join(f"{f}:{fn}" for f, fn in path))
    print(f"moves between files: {len(files) - 1} | distinct files: {len(set(files))} | "
          f"entries into advrl/tasks/attack.py: {files.count('advrl/tasks/attack.py')}")


if __name__ == "__main__":
    main()
