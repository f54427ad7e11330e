# DeepSpeed ZeRO stage 1 through accelerate, for GPU users training the Janus-size backbone
# (AdamW moments sharded over the GPUs; bf16). See unildr_lab/distributed.py for the loop.
#   accelerate launch --config_file benchmarks/accelerate_zero1.yaml train_janus.py
compute_environment: LOCAL_MACHINE
distributed_type: DEEPSPEED
deepspeed_config:
  zero_stage: 1
  gradient_accumulation_steps: 1
  gradient_clipping: 1.0
  offload_optimizer_device: none
  offload_param_device: none
  zero3_init_flag: false
mixed_precision: bf16
machine_rank: 0
num_machines: 1
num_processes: 8          # GPUs on this machine
rdzv_backend: static
same_network: true
use_cpu: false
