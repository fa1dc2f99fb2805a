# Paper Table 5: scene-sampling strategies (full RecoverFly otherwise).
study: sampling
variants:
  - name: uniform
    label: "Uniform Sampling (one stage)"
    components: {}
    set: {curriculum.stage1: uniform, curriculum.stage2: null}
  - name: original
    label: "Original Distribution (two stages)"
    components: {}
    set: {curriculum.stage1: empirical, curriculum.stage2: empirical}
  - name: curriculum
    label: "Two-Stage Curriculum"
    components: {}
    set: {curriculum.stage1: empirical, curriculum.stage2: quota}
