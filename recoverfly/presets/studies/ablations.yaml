# Paper Table 4: incremental component ablation (all from the same initial policy and dataset).
study: ablations
variants:
  - name: id1
    label: "ID 1: token-level PPO"
    components: {failure_replay: false, kl: false, two_stage: false}
    set: {replay.enabled: false, kl.enabled: false, curriculum.stage2: null}
  - name: id2
    label: "ID 2: + failure replay"
    components: {failure_replay: true, kl: false, two_stage: false}
    set: {replay.enabled: true, kl.enabled: false, curriculum.stage2: null}
  - name: id3
    label: "ID 3: + reference KL"
    components: {failure_replay: true, kl: true, two_stage: false}
    set: {replay.enabled: true, kl.enabled: true, curriculum.stage2: null}
  - name: id4
    label: "ID 4: + two-stage curriculum (RecoverFly)"
    components: {failure_replay: true, kl: true, two_stage: true}
    set: {replay.enabled: true, kl.enabled: true, curriculum.stage1: empirical, curriculum.stage2: quota}
