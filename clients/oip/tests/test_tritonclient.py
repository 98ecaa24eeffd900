"""Triton's client (tritonclient, HTTP and gRPC) against the server's Open Inference
Protocol: health, metadata, inference equal to `/v1/complete`'s (binary tensors, the
client's default, and JSON), parameters, and errors."""

from __future__ import annotations

import numpy as np
import pytest
import tritonclient.grpc as grpcclient
import tritonclient.http as httpclient
from tritonclient.utils import InferenceServerException

from conftest import Server, check, expected, poses

OUTPUTS = ["KEYPOINTS", "IMPUTED", "PART_STATUS", "RADIUS_50", "RADIUS_90"]


def clients(server: Server) -> list[tuple[str, object, object]]:
    return [
        ("http", httpclient, httpclient.InferenceServerClient(url=server.http)),
        ("grpc", grpcclient, grpcclient.InferenceServerClient(url=server.grpc)),
    ]


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_health_and_metadata(server: Server, transport: str) -> None:
    _, _, client = next(c for c in clients(server) if c[0] == transport)
    assert client.is_server_live()
    assert client.is_server_ready()
    assert client.is_model_ready(server.model)
    assert client.is_model_ready(server.model, server.version)
    # the gRPC client answers protobuf messages unless asked for JSON
    as_json = {} if transport == "http" else {"as_json": True}
    meta = client.get_server_metadata(**as_json)
    model = client.get_model_metadata(server.model, **as_json)
    assert meta["name"] == "sdr-gain"
    assert model["name"] == server.model
    assert model["versions"] == [server.version]
    if transport == "http":  # Triton's own gRPC proto has no `properties` (field 6)
        assert model["properties"]["parts"] == "pose"
    assert [t["name"] for t in model["inputs"]] == ["KEYPOINTS", "BBOX"]
    assert [t["name"] for t in model["outputs"]] == OUTPUTS


@pytest.mark.parametrize("transport", ["http", "grpc"])
@pytest.mark.parametrize("binary", [True, False])
def test_infer_equals_v1_complete(server: Server, transport: str, binary: bool) -> None:
    _, module, client = next(c for c in clients(server) if c[0] == transport)
    sent = poses()
    keypoints = module.InferInput("KEYPOINTS", list(sent.shape), "FP32")
    if transport == "http":
        keypoints.set_data_from_numpy(sent, binary_data=binary)
        outputs = [module.InferRequestedOutput(n, binary_data=binary) for n in OUTPUTS]
    else:  # gRPC: always raw contents
        keypoints.set_data_from_numpy(sent)
        outputs = [module.InferRequestedOutput(n) for n in OUTPUTS]
    result = client.infer(
        server.model,
        [keypoints],
        outputs=outputs if not binary else None,  # None: all outputs, in binary over HTTP
        request_id="frame-7",
        parameters={"layout": "openpose18", "min_confidence": 0.0},
    )
    got = {n: result.as_numpy(n) for n in OUTPUTS}
    assert got["KEYPOINTS"].dtype == np.float32 and got["KEYPOINTS"].shape == (2, 18, 3)
    assert got["IMPUTED"].dtype == np.bool_ and got["IMPUTED"].shape == (2, 18)
    assert got["PART_STATUS"].shape == (2, 1)
    check(expected(server, sent), got, sent)
    response = result.get_response() if transport == "http" else result.get_response(as_json=True)
    assert response["id"] == "frame-7"
    assert response["model_name"] == server.model


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_coco17_with_a_threshold(server: Server, transport: str) -> None:
    _, module, client = next(c for c in clients(server) if c[0] == transport)
    coco = np.array(
        [[[100 + 3 * i, 200 + 10 * i, 0.05 if i == 9 else 0.9] for i in range(17)]],
        dtype=np.float32,
    )
    keypoints = module.InferInput("KEYPOINTS", [1, 17, 3], "FP32")
    keypoints.set_data_from_numpy(coco)
    result = client.infer(
        server.model, [keypoints], parameters={"layout": "coco17", "min_confidence": 0.1}
    )
    want = expected(server, coco, "coco17", 0.1)
    np.testing.assert_array_equal(result.as_numpy("KEYPOINTS"), want.keypoints)
    np.testing.assert_array_equal(result.as_numpy("IMPUTED"), want.imputed)
    assert result.as_numpy("IMPUTED")[0, 9]


@pytest.mark.parametrize("transport", ["http", "grpc"])
def test_errors_name_the_field(server: Server, transport: str) -> None:
    _, module, client = next(c for c in clients(server) if c[0] == transport)
    sent = poses()
    wrong_shape = module.InferInput("KEYPOINTS", [2, 17, 3], "FP32")
    wrong_shape.set_data_from_numpy(sent[:, :17])
    with pytest.raises(InferenceServerException) as e:
        client.infer(server.model, [wrong_shape])
    assert "inputs[0].shape: KEYPOINTS must be [N, 18, 3]" in e.value.message()
    assert e.value.status() in ("400", "StatusCode.INVALID_ARGUMENT")

    fp64 = module.InferInput("KEYPOINTS", list(sent.shape), "FP64")
    fp64.set_data_from_numpy(sent.astype(np.float64))
    with pytest.raises(InferenceServerException) as e:
        client.infer(server.model, [fp64])
    assert "inputs[0].datatype: KEYPOINTS must be FP32, got FP64" in e.value.message()

    good = module.InferInput("KEYPOINTS", list(sent.shape), "FP32")
    good.set_data_from_numpy(sent)
    with pytest.raises(InferenceServerException) as e:
        client.infer(server.model, [good], parameters={"layout": "coco18"})
    assert "parameters.layout: unknown layout" in e.value.message()

    with pytest.raises(InferenceServerException) as e:
        client.infer("nope", [good])
    assert 'unknown model "nope"' in e.value.message()
    assert e.value.status() in ("404", "StatusCode.NOT_FOUND")
    # an unknown version: not ready over HTTP (404), NOT_FOUND over gRPC
    if transport == "http":
        assert not client.is_model_ready(server.model, "0.0.0")
    else:
        with pytest.raises(InferenceServerException) as e:
            client.is_model_ready(server.model, "0.0.0")
        assert "has no version" in e.value.message()
