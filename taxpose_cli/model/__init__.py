"""The networks: TAX-Pose (DGCNN embeddings, cross-object Transformer, heads, weighted SVD), the Goal Flow
baseline (also Trajectory Flow's per-step network) and the end-to-end baselines' step policy (``e2e``).
``build_network`` and ``network_loss`` pick one by ``cfg.model.method``."""

from __future__ import annotations


def build_network(cfg):
    """The network a Config asks for: TAXPose(cfg.model), GoalFlow(cfg.goal_flow) or StepPose(cfg.goal_flow)."""
    if cfg.model.method == "e2e":
        from taxpose_cli.model.step_policy import StepPose

        return StepPose(cfg.goal_flow)
    if cfg.model.method == "goal_flow":
        from taxpose_cli.model.goal_flow import GoalFlow

        return GoalFlow(cfg.goal_flow)
    from taxpose_cli.model.taxpose import TAXPose

    return TAXPose(cfg.model)


def network_loss(cfg):
    """The training loss of the Config's method, ``f(pred, T_gt, P_a, P_b, loss_cfg) -> LossTerms``."""
    if cfg.model.method == "e2e":
        from taxpose_cli.model.step_policy import step_loss

        return step_loss
    if cfg.model.method == "goal_flow":
        from taxpose_cli.model.goal_flow import goal_flow_loss

        return goal_flow_loss
    from taxpose_cli.losses import taxpose_loss

    return taxpose_loss


def num_goals(cfg) -> int:
    return cfg.goal_flow.num_goals if cfg.model.method in ("goal_flow", "e2e") else cfg.model.num_goals
