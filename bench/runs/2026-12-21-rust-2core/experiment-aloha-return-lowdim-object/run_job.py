# Runs one experiment step the way `ptpdata experiment`'s runner does (OMP_NUM_THREADS=1, stdout
# kept in logs/NAME.out, done/NAME.json with command, seconds, peak RSS, report), so the runner
# skips it. Used to evaluate a checkpoint on an idle core while the runner still trains.
import json, os, resource, subprocess, sys, time
exp, name, exe, *args = sys.argv[1:]
t0 = time.time()
p = subprocess.run([exe, *args], env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True)
secs = time.time() - t0
if p.returncode != 0:
    open(f"{exp}/logs/{name}.err", "w").write(p.stderr); sys.exit(p.returncode)
open(f"{exp}/logs/{name}.out", "w").write(p.stdout)
try: report = json.loads(p.stdout)
except ValueError: report = p.stdout
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
d = {"command": "ptpdata " + " ".join(args), "seconds": secs, "peak_rss_mib": rss, "report": report}
tmp = f"{exp}/done/{name}.json.tmp"
with open(tmp, "w") as f: json.dump(d, f, indent=2); f.flush(); os.fsync(f.fileno())
os.rename(tmp, f"{exp}/done/{name}.json")
print(f"{name} done in {secs:.0f} s")
