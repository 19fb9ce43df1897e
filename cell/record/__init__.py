"""The path from a published message to a durable MCAP record: the Zenoh bus, the message
types, their JSON codec, the Foxglove schemas, MCAP segments, the recorder and the bridge that
puts Python logging on the bus. Imports nothing else of ``cell`` and no driver, so a recorder
process, a viewer or ``cell ctl`` loads only this."""
