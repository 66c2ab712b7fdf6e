#!/usr/bin/env python3
"""Times Klipper's own calibrate_shaper.py work on a raw accelerometer file, imports and
plotting excluded: reading and the PSD (its parse_log: np.loadtxt, process_accelerometer_data)
then find_best_shaper, as its main() runs them. The peer figure beside
`cargo bench --bench calibrate` (docs/PERFORMANCE.md).

    python3 benches/klipper_calibrate_shaper.py KLIPPER_CLONE raw_data_x_b.csv [RUNS]

Needs numpy and matplotlib (the script imports it) in the Python that runs this.
"""
import importlib
import os
import sys
import time

klipper, path = sys.argv[1], sys.argv[2]
runs = int(sys.argv[3]) if len(sys.argv) > 3 else 3
sys.path.append(os.path.join(klipper, "klippy"))
sys.path.append(os.path.join(klipper, "scripts"))
shaper_calibrate = importlib.import_module(".shaper_calibrate", "extras")
import calibrate_shaper  # noqa: E402

for _ in range(runs):
    t = time.perf_counter()
    data = calibrate_shaper.parse_log(path)
    t_read = time.perf_counter() - t
    shaper_calibrate.ShaperCalibrate(printer=None).find_best_shaper(data, scv=5.0, logger=None)
    print("read+PSD %.2f s, with find_best_shaper %.2f s" % (t_read, time.perf_counter() - t))
