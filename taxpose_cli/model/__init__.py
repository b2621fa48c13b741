"""The networks: TAX-Pose (DGCNN embeddings, cross-object Transformer, heads, weighted SVD) and the
Goal Flow baseline. ``build_network`` and ``network_loss`` pick one by ``cfg.model.method``."""

from __future__ import annotations


def build_network(cfg):
    """The network a Config asks for: TAXPose(cfg.model) or GoalFlow(cfg.goal_flow)."""
    if cfg.model.method == "goal_flow":
        from taxpose_cli.model.goal_flow import GoalFlow

        return GoalFlow(cfg.goal_flow)
    from taxpose_cli.model.taxpose import TAXPose

    return TAXPose(cfg.model)


def network_loss(cfg):
    """The training loss of the Config's method, ``f(pred, T_gt, P_a, P_b, loss_cfg) -> LossTerms``."""
    if cfg.model.method == "goal_flow":
        from taxpose_cli.model.goal_flow import goal_flow_loss

        return goal_flow_loss
    from taxpose_cli.losses import taxpose_loss

    return taxpose_loss


def num_goals(cfg) -> int:
    return cfg.goal_flow.num_goals if cfg.model.method == "goal_flow" else cfg.model.num_goals
