"""Training on this machine (`d2sr train`): the command's settings and the three services'
configs composed from them (`config`), and the run itself (`local`): the run directory locked,
its config.yaml written, replay, learner and actors started as local processes that meet as
Zenoh peers through a hub session in this process (no router), watched and stopped in order,
with a progress bar, curve.png and, with --track, a tracker."""
