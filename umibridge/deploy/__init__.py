"""``umibridge deploy``: run a policy in closed loop on the Marvin (real or simulated).

Two kinds of policy sit behind the same ``select_action(observation) -> action`` interface:

* ``--policy DIR``: any LeRobot policy folder (``config.json`` + ``model.safetensors`` + its
  processors), e.g. the ``policy`` folder ``umibridge train-policy`` exports. It starts from the
  first frame of a held-out demonstration (``--dataset ROOT --episode N``) and is judged against it.
* ``--policy replay:<DATASET_ROOT>#<EPISODE>``: :class:`~umibridge.deploy.policies.ReplayPolicy` replays that episode's
  recorded ``action`` column (a check of the execution path itself).

Every action is the 20-D relative representation (docs/conventions.md): per arm the TCP pose at
t+1 relative to t plus the gripper opening. :class:`~umibridge.robots.marvin.marvin.MarvinRobot`
turns it into an absolute TCP target, solves the pymarvin IK and sends the joints through the
safety gate, so a learned policy and a replay take exactly the same path to the controller.

``run(DeployConfig(...)) -> figures`` is the stage; :mod:`umibridge.deploy.cli` its command line.

Examples::

    umibridge deploy --policy outputs/demo/policy/policy --dataset outputs/demo/datasets/marvin \
        --episode 9 --robot.type=marvin --dry-run true
    umibridge deploy --policy replay:outputs/demo/datasets/marvin#0 --robot.type=marvin --dry-run true
"""

from umibridge.deploy.closed_loop import make_robot, run, run_closed_loop, sim_scene_task
from umibridge.deploy.config_deploy import DeployConfig, parse_policy
from umibridge.deploy.policies import DeployError, LeRobotPolicy, ReplayPolicy, check_policy_folder

__all__ = ["DeployConfig", "DeployError", "LeRobotPolicy", "ReplayPolicy", "check_policy_folder", "make_robot",
           "parse_policy", "run", "run_closed_loop", "sim_scene_task"]
