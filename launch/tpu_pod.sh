#!/usr/bin/env bash
# Train on a Cloud TPU pod slice: the same command on every worker (--worker=all); each host reads its
# slice of the data and jax.distributed.initialize() finds the others from the TPU metadata.
#
#   launch/tpu_pod.sh TPU_NAME ZONE [extra ipjax.train flags...]
#   e.g. launch/tpu_pod.sh my-v5p-64 us-east5-a --config.data.batch_size=256
#
# Assumes the repository is checked out at ~/ipjax on every worker and data/KV are on a shared
# mount (or GCS FUSE) at the same path on every host.
set -euo pipefail
TPU_NAME=${1:?TPU name}
ZONE=${2:?zone}
shift 2
CONFIG=${CONFIG:-configs/pretrain.py}
WORKDIR=${WORKDIR:-/mnt/shared/runs/pretrain}
REPO=${REPO:-~/ipjax}

gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone "$ZONE" --worker=all --command "
  set -e
  cd $REPO
  pip install -q -c constraints.txt -e '.[torch]' 'jax[tpu]==0.10.2'
  python -m ipjax.train --config $CONFIG --workdir $WORKDIR $*
"
