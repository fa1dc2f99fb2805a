# Post-train a local OpenVLA-7B / AerialVLA checkpoint (a Hugging Face image-text-to-text
# directory: weights, config, tokenizer, image processor) with the paper's parameters, on GPUs:
#   recoverfly pretrain -c aerialvla --set policy.backbone.path=/models/aerialvla --set run.device=cuda
#   torchrun --nproc-per-node 8 -m recoverfly train --stage 1 -c aerialvla \
#       --set policy.backbone.path=/models/aerialvla --set run.device=cuda
# policy.backbone.path is the one key to set (kind: vlm refuses to run without it).
base: paper
run:
  dtype: bfloat16              # weights in bf16, autocast on CUDA; log-probs, KL, value head in fp32
policy:
  backbone: {kind: vlm, path: null}
  action_tokens: reuse_tail    # OpenVLA's way: the grammar's tokens on the vocabulary's last ordinary ids
  freeze_vision_tower: true
  gradient_checkpointing: true
  lora: {r: 64, alpha: 128, dropout: 0.05, target_modules: all-linear}  # the paper's adapter, on the LM
  value_hidden: 1024
bc:
  train: lora                  # behaviour cloning teaches recoverfly's grammar through the adapter
ppo:
  adapter: continue            # RL continues the init's own adapter (App. A.2)
