"""Our subset of the WOD-E2E protos (dial_trl/wod/proto.py): the .proto file and the runtime messages agree, with
the field numbers of the official definitions."""

from dial_trl.wod.proto import MESSAGES, PROTO_FILE, parse_proto


def test_proto_file_and_runtime_messages_agree():
    parsed = dict(parse_proto(PROTO_FILE.read_text()))
    assert set(parsed) == set(MESSAGES)
    for msg, fields in parsed.items():
        desc = MESSAGES[msg].DESCRIPTOR
        assert sorted((f.name, f.number) for f in desc.fields) == sorted((f[2], f[3]) for f in fields)
    assert MESSAGES["E2EDFrame"].DESCRIPTOR.fields_by_name["preference_trajectories"].number == 8
    assert MESSAGES["E2EDChallengeSubmission"].DESCRIPTOR.fields_by_name["num_model_parameters"].number == 12
