"""The KServe Python SDK's clients (InferenceRESTClient with protocol v2, and
InferenceGRPCClient) against the server's Open Inference Protocol: readiness, inference equal
to `/v1/complete`'s, parameters, and errors."""

from __future__ import annotations

import asyncio

import grpc
import httpx
import numpy as np
import pytest
from kserve import (
    InferenceGRPCClient,
    InferenceRESTClient,
    InferInput,
    InferRequest,
    RESTConfig,
)

from conftest import Server, check, expected, poses

OUTPUTS = ["KEYPOINTS", "IMPUTED", "PART_STATUS", "RADIUS_50", "RADIUS_90"]


def request(server: Server, sent: np.ndarray, binary: bool, **parameters: object) -> InferRequest:
    keypoints = InferInput("KEYPOINTS", list(sent.shape), "FP32")
    keypoints.set_data_from_numpy(sent, binary_data=binary)
    return InferRequest(
        model_name=server.model,
        infer_inputs=[keypoints],
        request_id="frame-9",
        parameters=parameters or None,
    )


def rest_infer(server: Server, req: InferRequest, model: str | None = None) -> object:
    async def run() -> object:
        client = InferenceRESTClient(RESTConfig(protocol="v2", retries=0, timeout=30))
        base = f"http://{server.http}"
        assert await client.is_server_ready(base)
        assert await client.is_server_live(base)
        assert await client.is_model_ready(base, server.model)
        return await client.infer(base, req, model_name=model or server.model)

    return asyncio.run(run())


def grpc_infer(server: Server, req: InferRequest) -> object:
    async def run() -> object:
        async with InferenceGRPCClient(url=server.grpc, retries=0, timeout=30) as client:
            assert await client.is_server_ready()
            assert await client.is_server_live()
            assert await client.is_model_ready(server.model)
            return await client.infer(req)

    return asyncio.run(run())


@pytest.mark.parametrize("binary", [True, False])
def test_rest_infer_equals_v1_complete(server: Server, binary: bool) -> None:
    sent = poses()
    response = rest_infer(server, request(server, sent, binary, layout="openpose18"))
    assert response.model_name == server.model
    assert response.id == "frame-9"
    got = {o.name: o.as_numpy() for o in response.outputs}
    assert list(got) == OUTPUTS
    check(expected(server, sent), got, sent)


@pytest.mark.parametrize("binary", [True, False])
def test_grpc_infer_equals_v1_complete(server: Server, binary: bool) -> None:
    sent = poses()
    # the SDK's gRPC client sends no double parameters: a string of one
    response = grpc_infer(server, request(server, sent, binary, min_confidence="0.0"))
    assert response.model_name == server.model
    got = {o.name: o.as_numpy() for o in response.outputs}
    assert list(got) == OUTPUTS
    check(expected(server, sent), got, sent)


def test_coco17_with_a_threshold(server: Server) -> None:
    coco = np.array(
        [[[100 + 3 * i, 200 + 10 * i, 0.05 if i == 9 else 0.9] for i in range(17)]],
        dtype=np.float32,
    )
    want = expected(server, coco, "coco17", 0.1)
    for infer in (rest_infer, grpc_infer):
        # the SDK's gRPC client sends no double parameters: a string of one
        req = request(server, coco, True, layout="coco17", min_confidence="0.1")
        response = infer(server, req)
        got = {o.name: o.as_numpy() for o in response.outputs}
        np.testing.assert_array_equal(got["KEYPOINTS"], want.keypoints)
        np.testing.assert_array_equal(got["IMPUTED"], want.imputed)


def test_errors_name_the_field(server: Server) -> None:
    sent = poses()[:, :17]
    with pytest.raises(httpx.HTTPStatusError) as e:
        rest_infer(server, request(server, sent, False))
    assert e.value.response.status_code == 400
    assert "inputs[0].shape: KEYPOINTS must be [N, 18, 3]" in e.value.response.json()["error"]
    with pytest.raises(grpc.RpcError) as g:
        grpc_infer(server, request(server, sent, True))
    assert g.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "inputs[0].shape: KEYPOINTS must be [N, 18, 3]" in g.value.details()
    with pytest.raises(httpx.HTTPStatusError) as e:
        rest_infer(server, request(server, poses(), False), model="nope")
    assert e.value.response.status_code == 404
    assert 'unknown model "nope"' in e.value.response.json()["error"]
