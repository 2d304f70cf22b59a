<!-- The cart double pendulum as its MJCF describes it (gymnasium's InvertedDoublePendulum geometry). -->
<params name="nominal" description="cart double pendulum as designed"/>
