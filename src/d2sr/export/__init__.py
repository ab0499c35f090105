"""Export: a run's trained actor with its normalisers folded in, as one file that onnxruntime or
`torch.jit.load` runs without d2sr (`d2sr export`).

Inputs `observation` [B, obs_dim] and `desired_goal` [B, goal_dim] (float32, raw as the env
gives them), output `action` [B, act_dim] in [-1, 1]: the deterministic action the actors take
in test episodes. The file names its env, method and training progress (ONNX metadata props,
TorchScript extra file `d2sr.json`), so `d2sr evaluate FILE` can test it. At export time it is
run on recorded observations (the run's episode log, else fresh env steps) against the PyTorch
policy, and the largest difference is printed; above 1e-4 the export fails.

Modules: `formats` (the exported file: writing one, reading and running one), `exporter` (a
run's policy exported and checked).
"""
