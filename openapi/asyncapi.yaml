asyncapi: 3.0.0
info:
  title: Pharos sockets
  version: '1'
  description: 'The WebSocket side of the Pharos airspace server: a UAV posts telemetry and receives its
    exclusive-space lease every tick; an operator watches the whole airspace. Defaults: a tick every 100
    ms, a lease valid for 2 tick periods, a UAV stale after 3 tick periods without telemetry (its lease
    becomes a contingency volume grown by up to 2 m), reports faster than 20 m/s refused. A report must
    lie inside the lease it names, widened by 1e-06 m (naming none: inside one of the UAV''s 3 newest);
    one naming a lease older than the UAV''s 4 newest is not checked. Connections: a handshake must arrive
    whole within 10 s; the server pings every 20 s and closes a socket that leaves a ping unanswered as
    long (1011); past 4096 connections from one address the handshake is refused with HTTP 429. What a
    client must do: docs/protocol.md. The REST API is openapi/openapi.json.'
defaultContentType: application/json
servers:
  pharos:
    host: '{host}:{port}'
    protocol: ws
    description: '`pharos serve` (wss behind a TLS-terminating proxy).'
    variables:
      host:
        default: 127.0.0.1
      port:
        default: '8000'
    security:
    - $ref: '#/components/securitySchemes/bearer'
    - $ref: '#/components/securitySchemes/accessToken'
channels:
  uav:
    address: /v1/uavs/{uav_id}/ws
    title: UAV socket
    description: 'Telemetry in (one JSON Telemetry per text frame, at the tick rate), this UAV''s lease
      out every tick. A refused message gets an error frame and the socket stays open; an accepted one
      gets no answer. Past 20 messages in one tick a socket takes turns with the others (slowed, never
      dropped). Token: the UAV''s own (scope uav) or admin.'
    parameters:
      uav_id:
        description: The registered UAV's id, `^[A-Za-z0-9._:-]{1,64}$`.
    messages:
      telemetry:
        $ref: '#/components/messages/telemetry'
      lease:
        $ref: '#/components/messages/lease'
      error:
        $ref: '#/components/messages/error'
    bindings:
      ws:
        method: GET
        headers:
          type: object
          properties:
            Authorization:
              type: string
              description: '`Bearer <token>` (preferred)'
        query:
          type: object
          properties:
            access_token:
              type: string
              description: the token, for clients that cannot set headers (browsers); used only when no
                well-formed Authorization header is given
        bindingVersion: 0.1.0
    x-close-codes:
    - code: 4401
      meaning: no bearer token, an unknown one, or the token was revoked while the socket was open
    - code: 4403
      meaning: 'the token may not use this channel: another UAV''s token, or a scope without the right'
    - code: 4404
      meaning: no UAV with this id is registered
    - code: 4410
      meaning: the UAV was deregistered while its socket was open
    - code: 1007
      meaning: a text frame that is not UTF-8
    - code: 1009
      meaning: a message larger than max_body_bytes (1000000 bytes by default)
    - code: 1011
      meaning: the client did not answer the server's keepalive ping
    - code: 1012
      meaning: the server is shutting down or restarting
  operator:
    address: /v1/airspace/ws
    title: Operator stream
    description: 'A snapshot first, then one diff per tick, each naming the frame it applies to. The client
      sends nothing but an occasional resync request (anything else is read and ignored). Token: scope
      operator or admin.'
    messages:
      snapshot:
        $ref: '#/components/messages/snapshot'
      diff:
        $ref: '#/components/messages/diff'
      resync:
        $ref: '#/components/messages/resync'
    bindings:
      ws:
        method: GET
        headers:
          type: object
          properties:
            Authorization:
              type: string
              description: '`Bearer <token>` (preferred)'
        query:
          type: object
          properties:
            access_token:
              type: string
              description: the token, for clients that cannot set headers (browsers); used only when no
                well-formed Authorization header is given
        bindingVersion: 0.1.0
    x-close-codes:
    - code: 4401
      meaning: no bearer token, an unknown one, or the token was revoked while the socket was open
    - code: 4403
      meaning: 'the token may not use this channel: another UAV''s token, or a scope without the right'
    - code: 1007
      meaning: a text frame that is not UTF-8
    - code: 1009
      meaning: a message larger than max_body_bytes (1000000 bytes by default)
    - code: 1011
      meaning: the client did not answer the server's keepalive ping
    - code: 1012
      meaning: the server is shutting down or restarting
operations:
  receiveTelemetry:
    action: receive
    channel:
      $ref: '#/channels/uav'
    summary: The server takes a UAV's reports.
    messages:
    - $ref: '#/channels/uav/messages/telemetry'
    reply:
      channel:
        $ref: '#/channels/uav'
      messages:
      - $ref: '#/channels/uav/messages/error'
  sendLease:
    action: send
    channel:
      $ref: '#/channels/uav'
    summary: Every tick, the UAV's lease.
    messages:
    - $ref: '#/channels/uav/messages/lease'
  sendAirspace:
    action: send
    channel:
      $ref: '#/channels/operator'
    summary: A snapshot, then one diff per tick.
    messages:
    - $ref: '#/channels/operator/messages/snapshot'
    - $ref: '#/channels/operator/messages/diff'
  receiveResync:
    action: receive
    channel:
      $ref: '#/channels/operator'
    summary: The server takes an operator's resync request.
    messages:
    - $ref: '#/channels/operator/messages/resync'
components:
  schemas:
    Constraint:
      properties:
        id:
          title: Id
          type: string
        volume:
          additionalProperties: true
          title: Volume
          type: object
        enu:
          $ref: '#/components/schemas/ConstraintEnu'
        geo:
          anyOf:
          - $ref: '#/components/schemas/ConstraintGeo'
          - type: 'null'
        cells:
          title: Cells
          type: integer
        start:
          anyOf:
          - type: string
          - type: 'null'
          title: Start
        end:
          anyOf:
          - type: string
          - type: 'null'
          title: End
        active:
          title: Active
          type: boolean
        reason:
          title: Reason
          type: string
        created_by:
          title: Created By
          type: string
        created_at:
          title: Created At
          type: string
      required:
      - id
      - volume
      - enu
      - geo
      - cells
      - start
      - end
      - active
      - reason
      - created_by
      - created_at
      title: Constraint
      type: object
    ConstraintEnu:
      properties:
        outline:
          items:
            items:
              type: number
            type: array
          title: Outline
          type: array
        z:
          items:
            type: number
          title: Z
          type: array
      required:
      - outline
      - z
      title: ConstraintEnu
      type: object
    ConstraintGeo:
      properties:
        outline:
          items:
            items:
              type: number
            type: array
          title: Outline
          type: array
        altitude:
          items:
            type: number
          title: Altitude
          type: array
      required:
      - outline
      - altitude
      title: ConstraintGeo
      type: object
    ErrorItem:
      properties:
        field:
          title: Field
          type: string
        message:
          title: Message
          type: string
      required:
      - field
      - message
      title: ErrorItem
      type: object
    Geodetic:
      additionalProperties: false
      description: WGS84 degrees, metres above the ellipsoid (only on maps with a geodetic origin).
      properties:
        lat:
          maximum: 90
          minimum: -90
          title: Lat
          type: number
        lon:
          maximum: 180
          minimum: -180
          title: Lon
          type: number
        alt:
          title: Alt
          type: number
      required:
      - lat
      - lon
      - alt
      title: Geodetic
      type: object
    Lease:
      description: |-
        An exclusive-space lease: the cuboid only this UAV may occupy from ``valid_from`` to
        ``valid_until``; when it expires without a newer one, hold inside it.
      properties:
        uav_id:
          title: Uav Id
          type: string
        tick:
          title: Tick
          type: integer
        version:
          title: Version
          type: integer
        kind:
          enum:
          - normal
          - contingency
          - conflict
          title: Kind
          type: string
        action:
          title: Action
          type: string
        issued_at:
          title: Issued At
          type: number
        valid_from:
          title: Valid From
          type: number
        valid_until:
          title: Valid Until
          type: number
        min:
          items:
            type: number
          title: Min
          type: array
        max:
          items:
            type: number
          title: Max
          type: array
        target:
          items:
            type: number
          title: Target
          type: array
      required:
      - uav_id
      - tick
      - version
      - kind
      - action
      - issued_at
      - valid_from
      - valid_until
      - min
      - max
      - target
      title: Lease
      type: object
    Metrics:
      properties:
        tick:
          title: Tick
          type: integer
        uavs:
          title: Uavs
          type: integer
        by_state:
          additionalProperties:
            type: integer
          title: By State
          type: object
        humans:
          title: Humans
          type: integer
        human_fear:
          title: Human Fear
          type: number
        human_fear_avg:
          title: Human Fear Avg
          type: number
        spatial_entropy:
          title: Spatial Entropy
          type: number
        spatial_entropy_normalised:
          title: Spatial Entropy Normalised
          type: number
        window_ticks:
          title: Window Ticks
          type: integer
        conflicts:
          title: Conflicts
          type: integer
        conflicts_total:
          title: Conflicts Total
          type: integer
        violations_total:
          title: Violations Total
          type: integer
        tick_ms:
          title: Tick Ms
          type: number
        tick_ms_p50:
          title: Tick Ms P50
          type: number
        tick_ms_p99:
          title: Tick Ms P99
          type: number
        fanout_ms:
          title: Fanout Ms
          type: number
        prepare_ms:
          title: Prepare Ms
          type: number
        ticks_overrun:
          title: Ticks Overrun
          type: integer
        ticks_late:
          title: Ticks Late
          type: integer
        telemetry_total:
          title: Telemetry Total
          type: integer
        telemetry_rejected:
          title: Telemetry Rejected
          type: integer
        store_reachable:
          title: Store Reachable
          type: boolean
        store_outages_total:
          title: Store Outages Total
          type: integer
        store_queued_ticks:
          title: Store Queued Ticks
          type: integer
        ticks_held:
          title: Ticks Held
          type: integer
        commits_not_durable:
          title: Commits Not Durable
          type: integer
        step_ms:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: Step Ms
        zones:
          anyOf:
          - $ref: '#/components/schemas/ZonesSummary'
          - type: 'null'
          default: null
        instances:
          anyOf:
          - additionalProperties:
              additionalProperties: true
              type: object
            type: object
          - type: 'null'
          default: null
          title: Instances
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Instance
      required:
      - tick
      - uavs
      - by_state
      - humans
      - human_fear
      - human_fear_avg
      - spatial_entropy
      - spatial_entropy_normalised
      - window_ticks
      - conflicts
      - conflicts_total
      - violations_total
      - tick_ms
      - tick_ms_p50
      - tick_ms_p99
      - fanout_ms
      - prepare_ms
      - ticks_overrun
      - ticks_late
      - telemetry_total
      - telemetry_rejected
      - store_reachable
      - store_outages_total
      - store_queued_ticks
      - ticks_held
      - commits_not_durable
      title: Metrics
      type: object
    Telemetry:
      additionalProperties: false
      description: |-
        One position report: ENU ``position`` (metres) or ``geodetic``, exactly one of the two;
        ``velocity`` ENU m/s; ``t`` the UAV's own unix time of the fix (server time if omitted);
        ``lease_version`` the version of the newest lease the UAV has received (recommended).
      properties:
        position:
          anyOf:
          - items:
              type: number
            maxItems: 3
            minItems: 3
            type: array
          - type: 'null'
          default: null
          title: Position
        geodetic:
          anyOf:
          - $ref: '#/components/schemas/Geodetic'
          - type: 'null'
          default: null
        velocity:
          items:
            type: number
          maxItems: 3
          minItems: 3
          title: Velocity
          type: array
        t:
          anyOf:
          - type: number
          - type: 'null'
          default: null
          title: T
        lease_version:
          anyOf:
          - minimum: 0
            type: integer
          - type: 'null'
          default: null
          title: Lease Version
      title: Telemetry
      type: object
    ZonesSummary:
      properties:
        count:
          title: Count
          type: integer
        metres:
          title: Metres
          type: number
        unowned:
          items:
            type: string
          title: Unowned
          type: array
        silent:
          additionalProperties:
            type: string
          title: Silent
          type: object
        owners:
          additionalProperties:
            anyOf:
            - type: string
            - type: 'null'
          title: Owners
          type: object
        here:
          items:
            type: string
          title: Here
          type: array
      required:
      - count
      - metres
      - unowned
      - silent
      - owners
      - here
      title: ZonesSummary
      type: object
    LeaseFrame:
      description: 'A lease as the UAV socket sends it: the Lease and its frame `type`.'
      allOf:
      - $ref: '#/components/schemas/Lease'
      - type: object
        required:
        - type
        properties:
          type:
            const: lease
          action:
            type: string
            enum:
            - hover
            - +x
            - -x
            - +y
            - -y
            - +z
            - -z
          min:
            minItems: 3
            maxItems: 3
          max:
            minItems: 3
            maxItems: 3
          target:
            minItems: 3
            maxItems: 3
    ErrorFrame:
      type: object
      description: A telemetry message the server refused; the socket stays open.
      required:
      - type
      - status
      - detail
      additionalProperties: false
      properties:
        type:
          const: error
        status:
          type: integer
          enum:
          - 404
          - 409
          - 422
          description: 'As the REST endpoint''s status: 404: the UAV was deregistered meanwhile (the socket
            closes with 4410 next); 409: `t` is older than the last accepted report (a delayed or repeated
            report); 422: not a valid Telemetry message, or a value the airspace refuses: outside the
            world, in a building, faster than max_speed, `t` more than 5 s ahead of the server''s clock,
            a `lease_version` never issued to this UAV, `geodetic` on a map without a geodetic origin'
        detail:
          type: array
          items:
            $ref: '#/components/schemas/ErrorItem'
    UavColumns:
      type: object
      description: 'Columnar UAV rows: the i-th entry of every list is one UAV.'
      required:
      - id
      - state
      - kind
      - rows
      properties:
        id:
          type: array
          items:
            type: string
        state:
          type: array
          items:
            type: string
            enum:
            - pending
            - idle
            - active
            - arrived
            - stale
            - conflict
            - held
            - landing
            - landed
        kind:
          type: array
          items:
            type: string
            enum:
            - none
            - normal
            - contingency
            - conflict
          description: 'The kind of the UAV''s lease (`none`: it has none yet).'
        rows:
          type: array
          description: One row per UAV, the columns of the snapshot's `uav_fields`; null where unknown
            (no telemetry, no lease, no destination).
          items:
            type: array
            minItems: 18
            maxItems: 18
            items:
              type:
              - number
              - 'null'
    HumanRows:
      type: array
      description: 'Every live pedestrian, in every frame: rows of `human_fields`.'
      items:
        type: array
        minItems: 5
        maxItems: 5
        items:
          type:
          - string
          - number
    SnapshotFrame:
      type: object
      description: 'The whole airspace: the first frame, the frame after one this socket could not take
        in time, and the answer to a resync request.'
      required:
      - type
      - tick
      - time
      - removed
      - metrics
      - uav_fields
      - human_fields
      - constraints
      - uavs
      - humans
      properties:
        type:
          const: snapshot
        tick:
          type: integer
          description: The tick this frame shows.
        time:
          type: number
          description: Server unix time of the frame (s).
        removed:
          type: array
          items:
            type: string
          description: Always empty in a snapshot.
        metrics:
          $ref: '#/components/schemas/Metrics'
        uav_fields:
          const:
          - x
          - y
          - z
          - vx
          - vy
          - vz
          - min_x
          - min_y
          - min_z
          - max_x
          - max_y
          - max_z
          - version
          - dest_x
          - dest_y
          - dest_z
          - telemetry_age
          - violations
        human_fields:
          const:
          - id
          - x
          - y
          - vx
          - vy
        constraints:
          type: array
          items:
            $ref: '#/components/schemas/Constraint'
          description: Every constraint in force or to come, as GET /v1/constraints lists them.
        uavs:
          $ref: '#/components/schemas/UavColumns'
        humans:
          $ref: '#/components/schemas/HumanRows'
    DiffFrame:
      type: object
      description: 'One tick''s changes against the frame of tick `after`: the UAVs whose row, state or
        kind changed (telemetry age alone does not count) and the ids removed since.'
      required:
      - type
      - tick
      - after
      - time
      - removed
      - metrics
      - uavs
      - humans
      properties:
        type:
          const: diff
        tick:
          type: integer
          description: The tick this frame shows.
        after:
          type: integer
          description: 'The tick of the frame this diff applies to: the previous frame on this socket
            (a tick that failed has no frame, so it may be less than `tick` - 1). Any other value is a
            gap: ask for a resync.'
        time:
          type: number
          description: Server unix time of the frame (s).
        removed:
          type: array
          items:
            type: string
          description: UAVs deregistered since the frame of tick `after`.
        metrics:
          $ref: '#/components/schemas/Metrics'
        uavs:
          $ref: '#/components/schemas/UavColumns'
        humans:
          $ref: '#/components/schemas/HumanRows'
        constraints:
          type: array
          items:
            $ref: '#/components/schemas/Constraint'
          description: Only when the list changed since the frame of `after`.
    ResyncRequest:
      type: object
      description: 'Ask for a snapshot: the next tick''s frame to this socket is one.'
      required:
      - type
      properties:
        type:
          const: resync
  messages:
    telemetry:
      name: telemetry
      title: Telemetry
      summary: 'One position report: exactly one of `position` (ENU m) or `geodetic`.'
      description: 'Name the lease you fly in `lease_version` (0 before the first): until a report names
        the newest lease, that lease is issued again unchanged. See docs/protocol.md.'
      contentType: application/json
      payload:
        $ref: '#/components/schemas/Telemetry'
      examples:
      - name: flying
        payload:
          position:
          - 13.2
          - -3.5
          - 30.5
          velocity:
          - 9.0
          - 0.0
          - 0.0
          t: 1767000000.18
          lease_version: 5310
    lease:
      name: lease
      title: Lease
      summary: This UAV's lease of the tick, every tick, newest only.
      description: The first frame after connecting is the current lease (if any). A slow socket skips
        to the newest lease; leases never arrive out of order on one connection. `version` is unique and
        increasing across the airspace. See docs/protocol.md.
      contentType: application/json
      payload:
        $ref: '#/components/schemas/LeaseFrame'
      examples:
      - name: a move one cell east
        payload:
          type: lease
          uav_id: u1
          tick: 1042
          issued_at: 1767000000.1
          valid_from: 1767000000.1
          valid_until: 1767000000.3
          version: 5310
          kind: normal
          action: +x
          min:
          - 12.0
          - -4.0
          - 30.0
          max:
          - 14.0
          - -3.0
          - 31.0
          target:
          - 13.5
          - -3.5
          - 30.5
    error:
      name: error
      title: Refused telemetry
      summary: The answer to a telemetry message the server refused.
      contentType: application/json
      payload:
        $ref: '#/components/schemas/ErrorFrame'
      examples:
      - name: a coordinate that is no number
        payload:
          type: error
          status: 422
          detail:
          - field: position.2
            message: Input should be a valid number
    snapshot:
      name: snapshot
      title: Airspace snapshot
      summary: Every UAV, lease and pedestrian, and the metrics.
      contentType: application/json
      payload:
        $ref: '#/components/schemas/SnapshotFrame'
    diff:
      name: diff
      title: Airspace diff
      summary: What changed in one tick; apply it to the state of the frame it names.
      description: 'A diff applies to the frame of tick `after`, which the server makes the previous frame
        on this socket (never a diff over a frame the socket did not send). A client whose previous frame
        has another tick lost one: it ignores diffs, sends a resync request and waits for the snapshot.
        See docs/protocol.md.'
      contentType: application/json
      payload:
        $ref: '#/components/schemas/DiffFrame'
    resync:
      name: resync
      title: Resync request
      summary: The operator asks for a snapshot.
      contentType: application/json
      payload:
        $ref: '#/components/schemas/ResyncRequest'
      examples:
      - name: after a gap
        payload:
          type: resync
  securitySchemes:
    bearer:
      type: http
      scheme: bearer
      description: '`Authorization: Bearer <token>` on the upgrade request.'
    accessToken:
      type: httpApiKey
      name: access_token
      in: query
      description: '`?access_token=<token>`, for clients that cannot set headers.'
