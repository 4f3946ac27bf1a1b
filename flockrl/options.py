"""Every list of allowed values, in one place, free of torch and Hydra: the app's config checks
its options against these (it reads its config before anything heavy loads), and the library
classes check their arguments against the same lists.

A value added here is a value both must handle: the modules named beside each list implement it.
"""

#: The graph shift operator of the aggregation (flockrl.keys.Aggregation): neighbours' mean, or sum.
SHIFTS = ("mean", "sum")
#: The GNN's activations (flockrl.learn.policy).
ACTIVATIONS = ("tanh", "relu", "elu", "gelu", "silu")
#: What the GNN does to z_i before its MLP (flockrl.learn.policy): nothing, running statistics, symlog.
INPUT_NORMS = ("none", "running", "symlog")
#: The experts, by name (flockrl.learn.experts): the clairvoyant global one, the neighbours-only local one.
EXPERTS = ("global_expert", "local_expert")
#: What the learner minimizes (flockrl.learn.imitation): the paper's MSE, or torch's Huber loss.
LOSSES = ("mse", "huber")
#: How the learner's step size moves over the run (flockrl.learn.imitation).
LR_SCHEDULES = ("constant", "cosine")
#: Where DAgger's collection runs (flockrl.learn.collector): this process, worker processes, Ray actors.
COLLECTOR_BACKENDS = ("direct", "process", "ray")
#: The neighbour search (flockrl.sim.neighbours): dense up to 256 agents then a cell list, or either.
NEIGHBOUR_BACKENDS = ("auto", "dense", "cell_list")
#: Where FlockingEnv's dense pair pass runs as the C++ kernel (flockrl.sim.pair_kernel): if it builds, always, never.
PAIR_KERNEL_MODES = ("auto", "on", "off")
#: The environment's FLOCKRL_KERNELS (flockrl.kernels): flockrl's C++ kernels where they build, or the torch paths.
KERNELS_SWITCH = ("on", "off")
#: How the random flock places its agents (flockrl.sim.sampling).
INIT_METHODS = ("auto", "flock", "agent")
#: What failed agents do (flockrl.sim.comms): stop transmitting, or also stop obeying.
FAILURES = ("silent", "crash")
#: The experiment trackers (flockrl.app.results.loggers).
LOGGERS = ("none", "csv", "tensorboard", "wandb", "mlflow")
#: What the archive records (flockrl.archive): the training data and the Foxglove view, or the training data.
RECORD_TOPICS = ("all", "training")
#: What FlockingEnv shows the agents of their features and history (flockrl.sim.env): the raw sums, or symlog.
OBSERVATION_NORMS = ("none", "symlog")
#: What each agent of a flock is rewarded (flockrl.sim.env): the flock's reward, or its own share of it.
REWARDS = ("flock", "agent")
#: How flockrl-train learns (flockrl.app.training): imitation (DAgger), or PPO with a centralised or per-agent critic.
ALGORITHMS = ("dagger", "mappo", "ippo")
#: What a PPO critic reads (flockrl.learn.ppo): the agent's own history, or with its privileged place in the flock.
CRITICS = ("local", "global")
#: How neighbours' messages travel (flockrl.sim.comms, flockrl.flight): their floats' type on the wire.
MESSAGE_DTYPES = ("float32", "float16")
#: What flockrl-export writes (flockrl.flight.export): an ONNX model, or one dependency-free C file.
EXPORT_FORMATS = ("onnx", "c")
#: How a flight keeps time (flockrl.flight.world): every period waits for every robot, or a wall clock.
FLIGHT_MODES = ("lockstep", "realtime")
#: How zenoh sessions join the swarm (flockrl.flight.transport).
ZENOH_MODES = ("client", "peer", "router")
#: Where a run is watched live (flockrl.flight.live): nowhere, or foxglove-sdk's WebSocket server.
VIEWERS = ("none", "foxglove")
