"""Compare candidate JSONs (refine_accuracy --out) with the default's: per level/object the criteria, and a verdict.
usage: compare.py BASE.json CAND.json [CAND2.json ...]"""
import json, sys
base = json.load(open(sys.argv[1]))
def fmt(r):
    return (f"{100*r['add_s_recall_0.1d']:4.0f} {100*r['add_s_recall_0.02d']:4.0f} {r['median_rot_deg']:5.2f} "
            f"{100*r['ar']:5.1f} {r.get('poses_per_frame', float('nan')):6.1f} {r.get('seconds_per_frame', float('nan')):5.2f}")
for path in sys.argv[2:]:
    cand = json.load(open(path))
    worse, tot = [], {"p": [], "s": [], "bp": [], "bs": []}
    print(f"== {path} vs {sys.argv[1]}   (R0.1d R0.02d medrot AR poses s)")
    for key in base:
        if key not in cand: continue
        b = base[key]["default"]; c = cand[key]["default"] if "default" in cand[key] else None
        if c is None: continue
        flags = []
        for m in ("add_s_recall_0.1d", "add_s_recall_0.02d"):
            if c[m] < b[m] - 0.05 - 1e-9: flags.append(f"{m} {b[m]:.2f}->{c[m]:.2f}")
        if c["median_rot_deg"] > b["median_rot_deg"] + 0.1 - 1e-9: flags.append(f"medrot +{c['median_rot_deg']-b['median_rot_deg']:.2f}")
        if c["ar"] < b["ar"] - 5e-4: flags.append(f"AR {100*(c['ar']-b['ar']):+.1f}")
        tot["p"].append(c["poses_per_frame"]); tot["s"].append(c["seconds_per_frame"])
        tot["bp"].append(b["poses_per_frame"]); tot["bs"].append(b["seconds_per_frame"])
        print(f"  {key:14s} base {fmt(b)} | cand {fmt(c)}  {'WORSE: ' + '; '.join(flags) if flags else ''}")
        worse += [f"{key}: {f}" for f in flags]
    m = lambda v: sum(v) / len(v)
    print(f"  mean poses/frame {m(tot['bp']):.1f} -> {m(tot['p']):.1f}; mean s/frame {m(tot['bs']):.2f} -> {m(tot['s']):.2f}")
    print("  VERDICT:", "no criterion worse" if not worse else f"{len(worse)} worse")
