"""The path from a published message to a durable MCAP record: the Zenoh bus, the message
types, the Foxglove schemas, MCAP segments and the recorder. Imports nothing else of ``cell``
and no driver, so a recorder process, a viewer or ``cell ctl`` loads only this."""
