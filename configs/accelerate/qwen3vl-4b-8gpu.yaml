# accelerate launch --config_file configs/accelerate/qwen3vl-4b-8gpu.yaml \
#     scripts/train_planner.py sft --config configs/train-4b.toml ...
# One node, 8 GPUs, DeepSpeed ZeRO-2 in bf16 (the 4B model, its gradients and AdamW state
# fit in 8 x 80 GB sharded this way). Documented in docs/training.md; not run by the project.
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 2
  gradient_accumulation_steps: 4
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
mixed_precision: bf16
machine_rank: 0
num_machines: 1
num_processes: 8
rdzv_backend: static
same_network: true
use_cpu: false
