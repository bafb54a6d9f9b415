# medor-calibrate-xpbd output: XPBD parameters per category, fitted to recorded simulator motion
data:
- data/collect-s0
- data/collect-denim-s9
trials: 20
train_actions: 60
min_gain: 0.05
seed: 0
categories:
  Shirt:
    data:
    - data/collect-s0
    trials: 40
    train_actions: 60
    params:
      friction: 0.3
      damping: 0.95
      bend_compliance: 0.002
      relaxation: 1.6
      iterations: 5
    kept_defaults: true
    best_trial_params:
      friction: 0.01096511512142948
      damping: 0.8790397417156363
      bend_compliance: 0.02080850040160411
      relaxation: 1.6229002145015796
      iterations: 5
    held_out_error_mm: 41.3
    defaults_held_out_error_mm: 40.6
    no_motion_held_out_mm: 86.3
    held_out_actions: 20
    train_error_mm: 32.3
    defaults_train_error_mm: 42.8
    search_s: 2413.9
  Dress:
    data:
    - data/collect-s0
    trials: 20
    train_actions: 50
    params:
      friction: 0.13738868018360573
      damping: 0.8725308997405112
      bend_compliance: 0.016758806932866837
      relaxation: 1.851142613400437
      iterations: 8
    kept_defaults: false
    best_trial_params:
      friction: 0.13738868018360573
      damping: 0.8725308997405112
      bend_compliance: 0.016758806932866837
      relaxation: 1.851142613400437
      iterations: 8
    held_out_error_mm: 28.6
    defaults_held_out_error_mm: 44.1
    no_motion_held_out_mm: 85.8
    held_out_actions: 10
    held_out_trajectories: 2
    train_error_mm: 29.9
    defaults_train_error_mm: 40.4
    search_s: 1191.6
  Skirt:
    data:
    - data/collect-s0
    trials: 20
    train_actions: 50
    params:
      friction: 0.13738868018360573
      damping: 0.8725308997405112
      bend_compliance: 0.016758806932866837
      relaxation: 1.851142613400437
      iterations: 8
    kept_defaults: false
    best_trial_params:
      friction: 0.13738868018360573
      damping: 0.8725308997405112
      bend_compliance: 0.016758806932866837
      relaxation: 1.851142613400437
      iterations: 8
    held_out_error_mm: 33.6
    defaults_held_out_error_mm: 48.7
    no_motion_held_out_mm: 90.2
    held_out_actions: 10
    held_out_trajectories: 2
    train_error_mm: 34.4
    defaults_train_error_mm: 64.1
    search_s: 949.4
  Jumpsuit:
    data:
    - data/collect-s0
    trials: 20
    train_actions: 50
    params:
      friction: 0.5083125854402569
      damping: 0.8776020554597089
      bend_compliance: 0.01941821218709417
      relaxation: 1.0102034464892684
      iterations: 8
    kept_defaults: false
    best_trial_params:
      friction: 0.5083125854402569
      damping: 0.8776020554597089
      bend_compliance: 0.01941821218709417
      relaxation: 1.0102034464892684
      iterations: 8
    held_out_error_mm: 27.8
    defaults_held_out_error_mm: 32.0
    no_motion_held_out_mm: 55.8
    held_out_actions: 10
    held_out_trajectories: 2
    train_error_mm: 36.5
    defaults_train_error_mm: 44.6
    search_s: 1324.3
  Trousers:
    data:
    - data/collect-denim-s9
    trials: 20
    train_actions: 60
    params:
      friction: 0.17979082662560666
      damping: 0.9411507783373685
      bend_compliance: 0.025506416535684844
      relaxation: 1.8414835466696728
      iterations: 8
    kept_defaults: false
    best_trial_params:
      friction: 0.17979082662560666
      damping: 0.9411507783373685
      bend_compliance: 0.025506416535684844
      relaxation: 1.8414835466696728
      iterations: 8
    held_out_error_mm: 43.6
    defaults_held_out_error_mm: 52.5
    no_motion_held_out_mm: 75.9
    held_out_actions: 15
    held_out_trajectories: 3
    train_error_mm: 33.9
    defaults_train_error_mm: 52.9
    search_s: 1098.2
