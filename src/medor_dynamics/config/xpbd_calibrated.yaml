# medor-calibrate-xpbd output: XPBD parameters per category, fitted to recorded simulator motion
data:
- data/collect-s0
- data/collect-s3
trials: 40
train_actions: 60
min_gain: 0.05
seed: 0
categories:
  Dress:
    data:
    - data/collect-s3
    trials: 40
    train_actions: 60
    params:
      friction: 0.01096511512142948
      damping: 0.8790397417156363
      bend_compliance: 0.02080850040160411
      relaxation: 1.6229002145015796
      iterations: 5
    kept_defaults: false
    best_trial_params:
      friction: 0.01096511512142948
      damping: 0.8790397417156363
      bend_compliance: 0.02080850040160411
      relaxation: 1.6229002145015796
      iterations: 5
    held_out_error_mm: 33.1
    defaults_held_out_error_mm: 57.1
    no_motion_held_out_mm: 41.1
    held_out_actions: 10
    train_error_mm: 38.9
    defaults_train_error_mm: 59.1
    search_s: 607.4
  Skirt:
    data:
    - data/collect-s3
    trials: 40
    train_actions: 60
    params:
      friction: 0.1999403632287005
      damping: 0.9604302149770005
      bend_compliance: 0.020260047752795666
      relaxation: 1.893245866769917
      iterations: 5
    kept_defaults: false
    best_trial_params:
      friction: 0.1999403632287005
      damping: 0.9604302149770005
      bend_compliance: 0.020260047752795666
      relaxation: 1.893245866769917
      iterations: 5
    held_out_error_mm: 21.3
    defaults_held_out_error_mm: 81.3
    no_motion_held_out_mm: 50.0
    held_out_actions: 10
    train_error_mm: 35.8
    defaults_train_error_mm: 48.6
    search_s: 536.4
  Jumpsuit:
    data:
    - data/collect-s3
    trials: 40
    train_actions: 60
    params:
      friction: 0.33833851167344253
      damping: 0.9184190346129157
      bend_compliance: 0.012525685290520075
      relaxation: 1.5083125854402568
      iterations: 8
    kept_defaults: false
    best_trial_params:
      friction: 0.33833851167344253
      damping: 0.9184190346129157
      bend_compliance: 0.012525685290520075
      relaxation: 1.5083125854402568
      iterations: 8
    held_out_error_mm: 33.7
    defaults_held_out_error_mm: 40.0
    no_motion_held_out_mm: 63.9
    held_out_actions: 10
    train_error_mm: 39.0
    defaults_train_error_mm: 41.7
    search_s: 842.6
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
  Trousers:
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
      friction: 0.17979082662560666
      damping: 0.9411507783373685
      bend_compliance: 0.025506416535684844
      relaxation: 1.8414835466696728
      iterations: 8
    held_out_error_mm: 42.2
    defaults_held_out_error_mm: 40.0
    no_motion_held_out_mm: 67.7
    held_out_actions: 10
    train_error_mm: 32.0
    defaults_train_error_mm: 44.5
    search_s: 2154.7
