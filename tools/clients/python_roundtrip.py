"""Usage: python python_roundtrip.py BASE_URL CLIENT_PARENT_DIR SAMPLE_DIR

Once, not in CI: the client openapi-python-client generated from openapi/openapi.json against
a real gpcr serve: submit the sample pair, wait, read the transform, fetch the preview."""
import json, sys, time
sys.path.insert(0, sys.argv[2] if len(sys.argv) > 2 else ".")
from gpcr_client import Client
from gpcr_client.api.registrations import submit_registration, get_registration, get_registration_image
from gpcr_client.api.system import get_health, list_models
from gpcr_client.models import RegistrationUpload
from gpcr_client.types import File

base = sys.argv[1]
# The pair `gpcr sample DIR` writes.
SAMPLE = sys.argv[3] if len(sys.argv) > 3 else "sample"
c = Client(base_url=base, raise_on_unexpected_status=True)
print("health:", get_health.sync(client=c))
info = json.load(open(SAMPLE + "/sample.json"))
body = RegistrationUpload(
    source=File(payload=open(SAMPLE + "/source.depth.png", "rb"), file_name="source.depth.png"),
    target=File(payload=open(SAMPLE + "/target.depth.png", "rb"), file_name="target.depth.png"),
    options=json.dumps({"intrinsics": info["intrinsics"], "depth_scale": info["depth_scale"]}),
)
r = submit_registration.sync_detailed(client=c, body=body)
print("submit:", r.status_code, type(r.parsed).__name__)
job = r.parsed
while job.status.value not in ("succeeded", "failed", "canceled"):
    time.sleep(0.2)
    job = get_registration.sync(client=c, id=job.id)
print("status:", job.status.value, "success:", job.result.success)
print("transform:", job.result.transform)
print("ground truth:", info["transform"])
img = get_registration_image.sync_detailed(client=c, id=job.id, file="preview.png")
print("preview:", img.status_code, len(img.content), "bytes, PNG signature:", img.content[:8] == b"\x89PNG\r\n\x1a\n")
