"""ARM errors in plain words, with the fix; which of them are worth a retry.

Transient: throttling (429, honouring its Retry-After), server errors (5xx)
and connections that reset or time out. Everything else (quota, capacity,
validation, authorization) is the user's to fix and is raised at once.
"""

from __future__ import annotations

from azure.core.exceptions import (
    ClientAuthenticationError,
    HttpResponseError,
    ServiceRequestError,
    ServiceResponseError,
)

from minions.errors import LaunchError

# ARM / ACI / ACA error codes -> (what happened, what to do).
KNOWN: dict[str, tuple[str, str]] = {
    # ACI answers both its quotas with this code; the vCPU one names 'StandardCores' in the
    # message: "container group quota 'StandardCores' exceeded in region 'eastus'. Limit: '10',
    # Usage: '10' Requested: '1'." (MicrosoftDocs/azure-docs issue 51738); see QUOTA_BY_MESSAGE
    "ContainerGroupQuotaReached": (
        "the region's container group quota is used up",
        "delete leftovers (minions gc --backend azure --all), lower --max-actors, or ask for "
        "more in the portal: Subscriptions > Usage + quotas > Container Instances"),
    "StandardCoresQuotaExceeded": (
        "the region's ACI vCPU quota is used up",
        "lower --max-actors or --actor-vcpus, or ask for more cores in the portal: "
        "Subscriptions > Usage + quotas > Container Instances"),
    "ResourceRequestsExceedsQuota": (
        "the request is over the region's ACI quota",
        "lower --max-actors or the vCPUs per function, or ask for a quota increase"),
    "QuotaExceeded": (
        "a subscription quota is used up",
        "ask for a quota increase in the portal (Usage + quotas) or use fewer functions"),
    "ServiceUnavailable": (
        "the region has no capacity for these container groups now",
        "try again later, use another region (backend.azure.region), or smaller functions"),
    "SkuNotAvailable": (
        "the region does not offer this size",
        "use another region (backend.azure.region) or fewer vCPUs / less memory per function"),
    "InsufficientCapacity": (
        "the region has no capacity for this request now",
        "try again later or use another region (backend.azure.region)"),
    "InaccessibleImage": (
        "ACI could not pull the image",
        "check backend.azure.image, push it (infra/azure/README.md), and give the registry "
        "identity with AcrPull (registry_identity) or registry credentials"),
    "RegistryErrorResponse": (
        "the registry refused the pull",
        "check the image name and that registry_identity has AcrPull on the registry"),
    "ResourceGroupNotFound": (
        "the resource group does not exist",
        "create it (az group create) or deploy infra/azure/main.bicep, and check "
        "backend.azure.resource_group"),
    "SubscriptionNotFound": (
        "the subscription does not exist or is not visible to these credentials",
        "check backend.azure.subscription_id (az account show)"),
    "MissingSubscriptionRegistration": (
        "the subscription is not registered for the service",
        "az provider register -n Microsoft.ContainerInstance (and Microsoft.App for the GPU "
        "learner)"),
    "AuthorizationFailed": (
        "these credentials may not do this",
        "give the identity Contributor on the resource group (az role assignment create)"),
    "InvalidAuthenticationToken": (
        "Azure refused the credentials' token",
        "az login again, or check the managed identity / service principal"),
    "ExpiredAuthenticationToken": ("the credentials' token expired", "az login again"),
    "InvalidRequestContent": (
        "Azure refused the request as malformed",
        "check the [backend.azure] options (image, registry, subnet)"),
    "InvalidContainerGroupUpdate": (
        "a container group of that name exists with other settings",
        "remove leftovers with minions gc --backend azure --all"),
    "SubnetNotFound": ("the subnet does not exist", "check backend.azure.subnet_id"),
    "InvalidOsType": ("the image's OS does not match", "build the image for linux/amd64"),
    "ContainerAppsEnvironmentNotFound": (
        "the Container Apps environment does not exist",
        "check backend.azure.containerapps_environment_id (infra/azure/main.bicep output)"),
    "WorkloadProfileNotFound": (
        "the environment has no such GPU workload profile",
        "deploy infra/azure/main.bicep with gpuType set, or set backend.azure.gpu_profile_name"),
}

QUOTA_BY_MESSAGE = {"StandardCores": "StandardCoresQuotaExceeded"}
"""A ContainerGroupQuotaReached whose message names this quota gets that entry's hint."""
OPERATION_FAILED = "OperationFailed"
"""What a failed long-running operation is called here when its status resource has no
`error` (the ARM async-operations doc makes it optional: https://learn.microsoft.com/en-us/
azure/azure-resource-manager/management/async-operations): the SDK then raises an
HttpResponseError without a code, and the resource itself must say why."""
KNOWN[OPERATION_FAILED] = (
    "Azure's operation failed without saying why",
    "read the resource's events (az container show / az containerapp revision list) for the "
    "reason; a bad image or registry identity is the usual one")
TEXT_HINTS = (("pull", "InaccessibleImage"), ("quota", "QuotaExceeded"),
              ("capacity", "InsufficientCapacity"))
"""Words in a resource's events, and the entry whose fix they call for."""

CONNECTION_ERRORS = (ServiceRequestError, ServiceResponseError, ConnectionError, TimeoutError)


def error_code(exc: BaseException) -> str:
    if isinstance(exc, HttpResponseError):
        error = getattr(exc, "error", None)
        code = getattr(error, "code", None)
        if code:
            return str(code)
        if exc.status_code in (200, 201, 202):
            return OPERATION_FAILED   # an error on a 2xx: a poll that said Failed, no more
        status = getattr(exc, "status_code", None)
        return f"HTTP {status}" if status else type(exc).__name__
    return type(exc).__name__


def is_transient(exc: BaseException) -> bool:
    """429, 5xx and connection resets; never quota, capacity or validation errors."""
    if isinstance(exc, ClientAuthenticationError):
        return False
    if isinstance(exc, CONNECTION_ERRORS):
        return True
    if isinstance(exc, HttpResponseError):
        if error_code(exc) in KNOWN:
            return False
        status = exc.status_code or 0
        return status == 429 or status >= 500
    return False


def retry_after_s(exc: BaseException) -> float | None:
    """Seconds the service asked us to wait (a Retry-After header), if it did."""
    response = getattr(exc, "response", None)
    headers = getattr(response, "headers", None)
    if not headers:
        return None
    raw = headers.get("Retry-After") or headers.get("retry-after")
    try:
        return max(0.0, float(raw)) if raw is not None else None
    except ValueError:
        return None


def explain(exc: BaseException, doing: str) -> str:
    """`doing` failed: what Azure said, in plain words, and what to do about it."""
    code = error_code(exc)
    message = _service_message(exc)
    known = KNOWN.get(code)
    for quota, entry in QUOTA_BY_MESSAGE.items():
        if code == "ContainerGroupQuotaReached" and quota in message:
            known = KNOWN[entry]
    if known:
        what, fix = known
        return f"{doing}: {what} ({code}: {message}). Fix: {fix}"
    if isinstance(exc, ClientAuthenticationError):
        return (f"{doing}: Azure refused the credentials ({message}). Fix: az login, or set "
                "AZURE_CLIENT_ID / AZURE_TENANT_ID / AZURE_CLIENT_SECRET for a service principal")
    if isinstance(exc, CONNECTION_ERRORS):
        return f"{doing}: could not reach Azure ({message}). Fix: check the network and endpoint"
    return f"{doing}: Azure answered {code} ({message})"


def hint_from_text(text: str) -> str:
    """The fix a resource's events call for ('Failed to pull image ...': the image's), or ''."""
    lowered = text.lower()
    for word, code in TEXT_HINTS:
        if word in lowered:
            what, fix = KNOWN[code]
            return f" Likely: {what}. Fix: {fix}"
    return ""


def launch_error(exc: BaseException, doing: str) -> LaunchError:
    return LaunchError(explain(exc, doing))


def _service_message(exc: BaseException) -> str:
    error = getattr(exc, "error", None)
    message = getattr(error, "message", None)
    text = str(message) if message else str(getattr(exc, "message", "") or exc)
    return " ".join(text.split())[:400]
