# Ray cluster launcher config for machines you already have (your own servers, or cloud VMs made by
# other means), each with Docker and SSH: `ray up deploy/ray/cluster.yaml`. Every node runs the
# image of deploy/Dockerfile, so the head, the workers and the job all have the same code and Ray.
# For AWS/GCP/Azure autoscaling, swap `provider` (and add available_node_types) as in Ray's examples;
# the docker and start sections below stay as they are. docs/deployment.md walks through it.
#
#   ray up deploy/ray/cluster.yaml              # start (from a machine with this repo and the same Ray)
#   ray dashboard deploy/ray/cluster.yaml       # forwards the head's 8265 to 127.0.0.1:8265 over SSH
#   RAY_ADDRESS=http://127.0.0.1:8265 VGAIFOSO_METRICS_HOST=HEAD_PRIVATE_IP VGAIFOSO_METRICS_PORT=9400 \
#     python -m services.submit                 # the same submission the compose trainer makes
# (HEAD_PRIVATE_IP: the head's address on the private network Prometheus scrapes from, never 0.0.0.0.)
#   ray down deploy/ray/cluster.yaml
# Ray 2.61 authenticates with a token: `ray up` ships this machine's (~/.ray/auth_token, made if
# missing) to every node, and `ray job submit`/services.submit here send the same one.
cluster_name: vgaifoso

provider:
  type: local
  # Replace with the machines' addresses; the launcher reaches them over SSH.
  head_ip: HEAD_HOST
  worker_ips: [WORKER_HOST_1, WORKER_HOST_2]

auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519

# The local provider starts one worker per worker_ips entry; it does not autoscale beyond them.
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 5

docker:
  # Build with deploy/Dockerfile and push it where every node can pull it; the tag pins the code.
  image: registry.example.com/vgaifoso:0.1.0
  container_name: vgaifoso_ray
  pull_before_run: true
  run_options:
    # Ray's object store is in /dev/shm; give it room (the launcher's default is a share of RAM).
    - --shm-size=8g
    - --ulimit nofile=65536:65536
    # On GPU nodes add: --gpus all (the image then needs the GPU build, see deploy/Dockerfile).

file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []
# Everything is in the image: nothing to install on the nodes.
initialization_commands: []
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

# GCS on 6380 (6379 is Redis's port, should a Redis replay store run on the head). The dashboard and
# job API stay on the head's loopback: reach them through `ray dashboard` (an SSH tunnel), never open.
# The head offers no CPUs, so rollout workers go to the worker nodes; learners (num_cpus=0) stay on it.
head_start_ray_commands:
  - ray stop
  - >-
    ray start --head --port=6380 --dashboard-host=127.0.0.1 --metrics-export-port=8080
    --num-cpus=0 --disable-usage-stats --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6380 --metrics-export-port=8080 --disable-usage-stats
