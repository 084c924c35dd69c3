# Distributed data parallel, stacked after a job config:
#   egopose fit --config conf/lifting.yaml --config conf/trainer/ddp.yaml --trainer.devices 4
# forward_sync_buffers=false (torch >= 2.13; it replaces the deprecated broadcast_buffers): a rank with fewer
# validation batches must not wait in a BatchNorm buffer broadcast (DDP broadcasts buffers from rank 0 before
# every forward, a collective); buffers are still synced once at start. Metrics reduce at epoch end from
# sum/count states.
trainer:
  strategy:
    class_path: lightning.pytorch.strategies.DDPStrategy
    init_args:
      forward_sync_buffers: false
      find_unused_parameters: false
  sync_batchnorm: false
