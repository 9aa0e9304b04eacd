# Settings every flowret Slurm script reads. Edit here, or export before `sbatch`.
# The root is an object store (or a shared filesystem path every node mounts).
: "${FLOWRET_ROOT:=s3://flowret-data/droid}"
: "${FLOWRET_DATASET:=droid}"
: "${FLOWRET_SOURCE:=/shared/tensorflow_datasets/droid/1.0.1}"
: "${FLOWRET_MANIFEST:=droid-target}"   # the retrieval run the policy trains on
: "${FLOWRET:=flowret}"
export FLOWRET_ROOT FLOWRET_DATASET FLOWRET_SOURCE FLOWRET_MANIFEST FLOWRET
