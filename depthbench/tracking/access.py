"""Who may read or write an experiment on a tracking server with MLflow's basic-auth app (``mlflow server --app-name
basic-auth``): its users and their permissions, through MLflow's auth client. ``depthbench.tracking.server grant`` is
the command."""
from __future__ import annotations

from collections.abc import Callable

from mlflow.exceptions import MlflowException

from depthbench.errors import DepthbenchError
from depthbench.tracking.redaction import redact
from depthbench.tracking.store import auth_error, check_store, ensure_experiment

__all__ = ["grant"]


def grant(uri: str, experiment: str, owners: list[str], readers: list[str],
          new_password: Callable[[str], str]) -> dict[str, str]:
    """Creates ``experiment`` (as a job would: tags included) and each user that does not exist yet, with the password
    ``new_password(user)`` gives, then EDIT on it to ``owners`` and READ to ``readers``; returns {user: permission}.
    Needs an admin's credentials in the environment."""
    from mlflow.server import get_app_client  # the server's Flask app: imported only by those who grant

    check_store(uri)
    exp_id = ensure_experiment(uri, experiment)
    client, done = get_app_client("basic-auth", tracking_uri=uri), {}
    try:
        for user, permission in [*((u, "EDIT") for u in owners), *((u, "READ") for u in readers if u not in owners)]:
            try:
                client.get_user(user)
            except MlflowException as e:
                if e.error_code != "RESOURCE_DOES_NOT_EXIST":
                    raise
                client.create_user(user, new_password(user))
            try:
                client.grant_user_permission(user, "experiment", exp_id, permission)
            except MlflowException as e:  # one grant per user and resource: replace it
                if e.error_code != "RESOURCE_ALREADY_EXISTS":
                    raise
                client.revoke_user_permission(user, "experiment", exp_id)
                client.grant_user_permission(user, "experiment", exp_id, permission)
            done[user] = permission
    except MlflowException as e:
        if (refused := auth_error(uri, e, experiment)) is not None:
            raise DepthbenchError(f"{refused} (grant needs the server's admin: MLFLOW_TRACKING_USERNAME={{admin user}} "
                                  f"and its password in MLFLOW_TRACKING_PASSWORD.)") from None
        raise DepthbenchError(f"granting on {redact(uri)} failed: {e.message}") from None
    return done
