"""Follow the config through the main command: every call into an advrl function whose arguments
include the config (cfg / acfg / a Config or DictConfig), recorded as the file it lives in; prints
the number of moves between files and how often the path enters advrl/tasks/attack.py."""
import os, sys
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
root = os.path.join(os.getcwd(), "advrl")
seq = []
def prof(frame, event, arg):
    if event != "call":
        return
    f = frame.f_code.co_filename
    if not f.startswith(root):
        return
    loc = frame.f_locals
    names = frame.f_code.co_varnames[:frame.f_code.co_argcount + frame.f_code.co_kwonlyargcount]
    has = False
    for n in names:
        if n == "self":
            continue
        v = loc.get(n)
        t = type(v).__name__
        is_root = t == "Config" or (t == "DictConfig" and "task" in v) or t in ("AttackSetup", "PhysicalPatchAttack")
        if is_root:
            has = True
            break
    if has:
        rel = os.path.relpath(f, os.getcwd())
        if not seq or seq[-1][0] != rel:
            seq.append((rel, frame.f_code.co_name))
sys.argv = ["advrl.run", "+experiment=straight", "attack.iterations=1", "eval.random_patches=1",
            f"hydra.run.dir={sys.argv[1]}"]
sys.setprofile(prof)
from advrl.run import cli
try:
    cli()
except SystemExit:
    pass
sys.setprofile(None)
files = [s[0] for s in seq]
print("path:", " -> ".join(f"{a}:{b}" for a, b in seq))
print("moves between files:", len(files) - 1, "| distinct files:", len(set(files)),
      "| entries into advrl/tasks/attack.py:", sum(1 for x in files if x == "advrl/tasks/attack.py"))
