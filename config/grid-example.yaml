# An example grid for `rosmotor grid config/grid-example.yaml --out grids/example`:
# one bag per run in grids/example/<name>/, then grids/example/report/report.md.
# Each run starts from the parameters file (--config, default paper.yaml) and may set:
#   name      bag directory name (default NN-<observer>-noise<a>-seed<s>)
#   observer  the active observer (added to controller.observers if needed)
#   noise     noise amplitude a;  seed: noise seed;  duration: simulated seconds
#   param     list of NODE.NAME=VALUE overrides, as `rosmotor launch --param`
#   mode      composed (default, all nodes in one process) or multi-process
- name: ii-clean
  observer: ii_observer
  noise: 0.0
  duration: 20
- name: sm-clean
  observer: sm_observer
  noise: 0.0
  duration: 20
- name: ii-noisy-k1-3
  observer: ii_observer
  noise: 3.0e-4
  seed: 1
  duration: 20
  param: [ii_observer.k1=3.0]
- observer: sm_observer
  noise: 3.0e-4
  seed: 1
  duration: 20
  mode: multi-process
