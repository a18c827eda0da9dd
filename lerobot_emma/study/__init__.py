"""The closed-loop study in the Bridge sim (`emma-sim-study`): expert demos -> `lerobot-train` per CoT
format -> `lerobot-eval`, one module per stage, each skipped when its output exists (rerunning resumes):

1. `record`: scripted-expert demos of each training layout through `emma-record-expert`, replayed on the
   action-token grid (`grid`) so that a policy predicting every action exactly reproduces its demos.
2. `references`: the scripted expert, and the expert whose actions pass through the real processors and
   the 256-bin action tokens (what a perfect policy could do).
3. `train`: `lerobot-train` per variant (`variants`: Emma-X, OpenVLA, ECoT, the ablations).
4. `open_loop`: teacher-forced action-token accuracy, first-frame margins and greedy generation on the
   training frames.
5. `evaluate`: `lerobot-eval --env.type=simpler_bridge` on the training and held-out layouts.
6. `report`: `study.json`, the docs/benchmarks.md table and the chart.

`cli` parses the flags and runs the stages in that order; `common` holds the study's folders and
commands. `released` evaluates a released checkpoint zero-shot (`emma-eval-released`).
"""
