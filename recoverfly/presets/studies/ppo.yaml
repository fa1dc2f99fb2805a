# Paper Appendix C: sequence-level vs token-level PPO (ID 1 setting: no replay, no KL, one stage).
study: ppo
variants:
  - name: sequence
    label: "Sequence-Level PPO"
    components: {}
    set: {ppo.level: sequence, replay.enabled: false, kl.enabled: false, curriculum.stage2: null}
  - name: token
    label: "Token-Level PPO"
    components: {}
    set: {ppo.level: token, replay.enabled: false, kl.enabled: false, curriculum.stage2: null}
